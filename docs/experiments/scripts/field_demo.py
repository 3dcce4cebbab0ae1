"""The paper's field protocol on SITL recordings, end to end, with a scripted console operator.

    .venv/bin/python docs/experiments/scripts/field_demo.py --out runs/field [--seeds 1 2 3]

For each seed: ``curiosity survey --sitl`` flies the orbit once and records its 30 views;
``curiosity annotate`` serves the operator console, where a scripted person in headless chromium
(tests/support/browser_operator.py) boxes the subject of every view from the simulator's truth. Then
``curiosity evaluate --scenes ... --starts 5 --budget 240`` runs every strategy from the same
evenly spaced start views (3 scenes x 5 starts, as the paper's real-imagery table). A scene
already surveyed and annotated is reused, so the script resumes where it stopped.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from curiosity_cli import main as curiosity  # noqa: E402
from flight.broker import free_port  # noqa: E402
from orbit.coco import read_document, read_space, unannotated  # noqa: E402
from tests.support.browser_operator import CHROMIUM, answer_requests, open_console  # noqa: E402

STRATEGIES = "random,orbit,jump7,jump10,hist0.2,hist0.7,uncertainty,oracle,agent"


def record(scene: Path, seed: int) -> None:
    """Survey the SITL scene of ``seed`` into ``scene`` and annotate it in the console."""
    from playwright.sync_api import sync_playwright

    if not (scene / "annotations.json").exists():
        flags = ["--sitl", "--seed", str(seed), "--clock-rate", "8", "--settle", "0.2"]
        if curiosity(["survey", *flags, "--out", str(scene)]) != 0:
            raise SystemExit(f"survey of seed {seed} failed (see {scene}/survey.json)")
    if not unannotated(read_document(scene)):
        return
    truth, port = read_space(scene / "sitl_truth"), free_port()
    with sync_playwright() as p, ThreadPoolExecutor(1) as pool:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True)
        page = browser.new_page(viewport={"width": 1180, "height": 720})
        session = pool.submit(curiosity, ["annotate", str(scene), "--port", str(port)])
        open_console(page, f"http://127.0.0.1:{port}/")
        answer_requests(page, truth, session.done, timeout_s=300.0)
        if session.result(timeout=30) != 0:
            raise SystemExit(f"annotating {scene} failed")
        browser.close()


def run(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--strategies", default=STRATEGIES)
    parser.add_argument("--budget", type=int, default=240)
    parser.add_argument("--starts", type=int, default=5)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--record-only", action="store_true", help="survey and annotate only")
    args = parser.parse_args(argv)
    scenes = [args.out / f"scene_{seed}" for seed in args.seeds]
    for scene, seed in zip(scenes, args.seeds, strict=True):
        record(scene, seed)
    if args.record_only:
        return 0
    return curiosity(
        [
            "evaluate",
            "--scenes",
            *map(str, scenes),
            "--starts",
            str(args.starts),
            "--budget",
            str(args.budget),
            "--strategies",
            args.strategies,
            "--workers",
            str(args.workers),
            "--out",
            str(args.out / "eval"),
        ]
    )


if __name__ == "__main__":
    sys.exit(run())
