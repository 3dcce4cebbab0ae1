"""Helpers shared by the tests (the shared fixtures themselves are in tests/conftest.py).

``browser_operator``: a scripted person answering the operator console in chromium;
``tiny_training``: training runs of seconds; ``processes``: ``curiosity`` subprocesses;
``data``: small synthetic inputs and readers of what runs write; ``aio``: bounded asyncio runs;
``rendering``: the session's cache of rendered scenes (the ``rendered`` fixture).
"""
