"""``curiosity fly`` refuses every bad command line before it connects, arms or starts
anything: exit status 2 and one line naming the option, never a traceback."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest

from curiosity_cli import main


class Payload:
    """A pickle that would run a command when loaded: ``weights_only`` must refuse it."""

    def __reduce__(self) -> tuple:
        return (print, ("pwned",))


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bad")
    malicious = root / "malicious.pt"
    malicious.write_bytes(pickle.dumps({"network": Payload()}))
    a_file = root / "a_file"
    a_file.write_text("not a directory")
    return {"malicious": malicious, "a_file": a_file, "root": root}


CASES = [
    (["--policy", "bogus"], "--policy bogus: unknown strategy"),
    (["--policy", "oracle"], "--policy oracle"),
    (["--standoff", "0"], "--standoff"),
    (["--standoff", "-60"], "--standoff"),
    (["--elevation", "95"], "--elevation"),
    (["--elevation", "-10"], "--elevation"),
    (["--operator-timeout", "0"], "--operator-timeout"),
    (["--detector", "bogus"], "--detector"),
    (["--policy", "agent", "--checkpoint", "/nonexistent.pt"], "not found"),
    (["--policy", "agent", "--checkpoint", "{malicious}"], "--policy agent"),
    (["--eval-space", "/nonexistent"], "--eval-space"),
    (["--clock-rate", "0"], "--clock-rate"),
    (["--max-radius", "nan"], "--max-radius"),
    (["--max-radius", "-1"], "--max-radius"),
    (["--max-altitude", "inf"], "--max-altitude"),
    (["--steps", "0"], "--steps"),
    (["--lap-moves", "-1"], "--lap-moves"),
    (["--lap-confidence", "1.5"], "--lap-confidence"),
    (["--frame-timeout", "0"], "--frame-timeout"),
    (["--mqtt", ":99999"], "--mqtt"),
    (["--stop-when-idle", "1"], "--stop-when-idle"),
    (["--camera-pitch", "-10"], "--camera-pitch: fixed_pitch_deg -10"),  # cannot see the orbit
    (["--camera-pitch", "nan"], "--camera-pitch"),
]


@pytest.mark.parametrize(("flags", "named"), CASES)
def test_bad_fly_arguments_are_refused_in_one_line(
    flags: list[str], named: str, bad_files: dict[str, Path], capsys: pytest.CaptureFixture
) -> None:
    flags = [f.format(**bad_files) for f in flags]
    with pytest.raises(SystemExit) as exit_info:
        main(["fly", "--sitl", *flags, "--out", str(bad_files["root"] / "out")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err
    assert not (bad_files["root"] / "out").exists()  # nothing was started or written


def test_a_bad_connection_url_and_a_file_as_out_are_refused(
    bad_files: dict[str, Path], capsys: pytest.CaptureFixture
) -> None:
    plain = ["--subject", "37.4,-122,10", "--camera", "http://127.0.0.1:9/x"]
    for flags, named in (
        (["--connect", "bogus://x", *plain, "--out", str(bad_files["root"] / "o")], "--connect"),
        (["--sitl", "--out", str(bad_files["a_file"])], "--out"),
        (["--connect", "udpin://0.0.0.0:14999", "--out", "x"], "--subject and --camera"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main(["fly", *flags])
        assert exit_info.value.code == 2
        assert named in capsys.readouterr().err


def test_resume_refuses_a_directory_without_a_flight_in_one_line(
    bad_files: dict[str, Path], capsys: pytest.CaptureFixture
) -> None:
    root = bad_files["root"]
    empty = root / "empty"
    empty.mkdir()
    broken = root / "broken"
    broken.mkdir()
    (broken / "mission.json").write_text('{"arguments": {"sitl": true, "steps": 4}}')
    (broken / "resume.pt").write_bytes(b"not a torch file")
    malicious = root / "malicious_resume"
    malicious.mkdir()
    (malicious / "mission.json").write_text('{"arguments": {"sitl": true}}')
    (malicious / "resume.pt").write_bytes((root / "malicious.pt").read_bytes())
    for directory, named in (
        (root / "nonexistent", "mission.json: not found"),
        (empty, "mission.json: not found"),
        (broken, "resume.pt: not a flight progress file"),
        (malicious, "resume.pt: not a flight progress file"),  # weights_only refuses it
    ):
        with pytest.raises(SystemExit) as exit_info:
            main(["fly", "--resume", str(directory)])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert named in err and "Traceback" not in err and "pwned" not in err, err
    with pytest.raises(SystemExit):
        main(["fly", "--sitl"])  # neither --out nor --resume
    assert "--out DIR is required" in capsys.readouterr().err


REAL_VEHICLE = [
    "--connect",
    "udp://:14540",
    "--subject",
    "1,2,3",
    "--camera",
    "http://127.0.0.1:1/",
]


@pytest.mark.parametrize("command", ["fly", "survey"])
def test_a_look_the_simulator_refuses_is_refused_in_one_line(
    command: str, bad_files: dict[str, Path], capsys: pytest.CaptureFixture
) -> None:
    """The look is checked by ``curiosity sitl`` itself (flight never imports the world), and
    its refusal reaches the user as this command's own one-line argument error."""
    out = bad_files["root"] / f"look_{command}"
    cases = (
        (["--sitl", "--style", "varied", "--texture-dir", "/nonexistent"], "/nonexistent is not"),
        (["--sitl", "--style", "sepia"], "invalid choice: 'sepia'"),
        (["--sitl", "--props", "3-1"], "--props"),
        (["--style", "varied", *REAL_VEHICLE], "--style: the simulated world's look needs --sitl"),
    )
    for flags, named in cases:
        with pytest.raises(SystemExit) as exit_info:
            main([command, *flags, "--out", str(out)])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert named in err and "Traceback" not in err, err
