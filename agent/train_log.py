"""Where training's numbers go: ``train.csv``/``eval.csv`` and a Rerun recording.

Every Rerun call of training is in this module. Each episode's scalars are logged on the
``episode`` timeline under ``train/<name>``, each evaluation's under ``eval/<name>``. A resumed
run cannot append to an .rrd file, so it writes ``train.resumed-<episode>.rrd`` with the
recording id of the first run: opened together in the viewer they show as one recording.
The CSV files are rewritten on resume without the rows after the checkpoint, which the resumed
run logs again; the evaluation at the checkpoint's own episode count is kept.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

TRAIN_FIELDS = (
    "episode",
    "return",
    "P_T",
    "P_0",
    "sum_u",
    "steps",
    "timed",
    "truncated",
    "loss",
    "epsilon",
    "guided",
    "n_obs_lo",
    "n_obs_hi",
    "scene_seed",
    "updates",
    "env_steps",
    "steps_per_s",
)
EVAL_FIELDS = ("episode", "return", "P_T", "P_1", "sum_u", "itb", "truncated")
RERUN_APP = "curiosity-train"


def _rerun_stream(path: Path, recording_id: str) -> Any:
    """A recording streaming to ``path``, or None if rerun cannot be imported."""
    try:
        import rerun as rr
    except ImportError:  # pragma: no cover - rerun-sdk is a dependency
        log.warning("rerun-sdk not importable: no %s", path.name)
        return None
    rec = rr.RecordingStream(RERUN_APP, recording_id=recording_id)
    rec.save(str(path))
    return rec


def _log_scalars(rec: Any, prefix: str, episode: int, values: dict[str, Any]) -> None:
    import rerun as rr

    rec.set_time("episode", sequence=episode)
    for name, value in values.items():
        if isinstance(value, int | float) and not isinstance(value, bool):
            rec.log(f"{prefix}/{name}", rr.Scalars(float(value)))


def _keep_rows_before(path: Path, fields: tuple[str, ...], episode: int) -> None:
    """Rewrite a CSV log without the rows of episodes >= ``episode`` (logged again on resume)."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["episode"]) < episode]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)


class TrainLog:
    """CSV rows and Rerun scalars of training episodes and evaluations."""

    def __init__(
        self, out_dir: Path, recording_id: str, resume_from: int | None, rerun: bool = True
    ) -> None:
        self.out_dir = Path(out_dir)
        self.paths = {"train": self.out_dir / "train.csv", "eval": self.out_dir / "eval.csv"}
        fields = {"train": TRAIN_FIELDS, "eval": EVAL_FIELDS}
        self._files, self._writers = {}, {}
        for kind, path in self.paths.items():
            if resume_from is not None:
                # A training row's episode is its index (the checkpoint holds 0..N-1), an
                # evaluation's the count of episodes done (the checkpoint at N follows the
                # evaluation at N, which a resumed run does not redo).
                last = resume_from + 1 if kind == "eval" else resume_from
                _keep_rows_before(path, fields[kind], last)
            fresh = resume_from is None or not path.exists()
            self._files[kind] = open(path, "w" if fresh else "a", newline="")  # noqa: SIM115
            self._writers[kind] = csv.DictWriter(
                self._files[kind], fieldnames=fields[kind], extrasaction="ignore"
            )
            if fresh:
                self._writers[kind].writeheader()
        name = "train.rrd" if not resume_from else f"train.resumed-{resume_from}.rrd"
        self.rrd_path = self.out_dir / name
        self._rec = _rerun_stream(self.rrd_path, recording_id) if rerun else None

    def _write(self, kind: str, row: dict[str, Any]) -> None:
        self._writers[kind].writerow(row)
        self._files[kind].flush()
        if self._rec is not None:
            values = {k: v for k, v in row.items() if k != "episode"}
            _log_scalars(self._rec, kind, int(row["episode"]), values)

    def episode(self, row: dict[str, Any]) -> None:
        """One training episode (the keys of TRAIN_FIELDS)."""
        self._write("train", row)

    def evaluation(self, row: dict[str, Any]) -> None:
        """One evaluation on the held-out scenes (the keys of EVAL_FIELDS)."""
        self._write("eval", row)

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        if self._rec is not None:
            self._rec.flush()
            self._rec.disconnect()
            self._rec = None


__all__ = ["EVAL_FIELDS", "TRAIN_FIELDS", "TrainLog"]
