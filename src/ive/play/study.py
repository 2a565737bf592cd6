"""A human study on disk: one run directory per session, ``STUDY/<mode>/<participant>/``, and the study's own
table, so `ive report STUDY` shows every participant grouped by mode, and `ive compare --runs` takes the
sessions beside the agents.

`write_study_index(study)` writes ``STUDY/comparison.json`` (the finished sessions as given runs, marked
``"study": true``, and those left out), ``table.md``, ``table.csv`` and the figures, from what is on disk:
`ive play --study` calls it whenever a session ends or pauses. It never writes over a comparison directory
that is not a study's. This module knows nothing of HTTP.
"""

from __future__ import annotations

import json
import os
from datetime import UTC, datetime
from pathlib import Path

from ive.compare.aggregate import COMPARISON_FILE, summarize_runs
from ive.compare.jobs import GIVEN, CompareError, given_runs, study_sessions
from ive.compare.tables import write_tables
from ive.methods.human import HUMAN_MODES
from ive.runs.config import ConfigError, ExploreConfig
from ive.runs.recorder import CONFIG_FILE

STUDY_KEY = "study"
"""The key of a study's comparison.json that tells it from a comparison `ive compare` wrote."""


def session_dir(study: Path, mode: str, participant: str) -> Path:
    """Where a participant's session in `mode` goes in the study directory `study`."""
    if mode not in HUMAN_MODES:
        raise ConfigError(f"--mode must be one of {', '.join(HUMAN_MODES)}; got {mode!r}")
    return Path(study) / mode / participant


def study_of(run_dir: Path) -> Path | None:
    """The study directory a session's run directory lies in (``STUDY/<mode>/<participant>/``), or None."""
    run_dir = Path(run_dir).resolve()
    study = run_dir.parent.parent
    if run_dir.parent.name not in HUMAN_MODES or not is_study(study):
        return None
    return study


def is_study(path: Path) -> bool:
    """Whether `path` is a study directory: its comparison.json says so, or it has none and holds sessions in
    ``<mode>/<participant>/``."""
    record = Path(path) / COMPARISON_FILE
    if record.is_file():
        try:
            return bool(json.loads(record.read_text()).get(STUDY_KEY))
        except (OSError, ValueError, AttributeError):
            return False
    return any(study_sessions(Path(path) / mode) for mode in HUMAN_MODES)


def write_study_index(study: Path) -> Path:
    """Write the study's comparison.json, table.md, table.csv and figures from its sessions; returns table.md.

    Raises:
        CompareError: when `study` holds a comparison that is not a study's (it is left as it is).
    """
    study = Path(study)
    if (study / COMPARISON_FILE).is_file() and not is_study(study):
        raise CompareError(f"{study} holds a comparison of `ive compare`, not a study: the study index is not written")
    runs, left_out = given_runs([study])
    methods = list(dict.fromkeys(method for method, _, _ in runs))
    config = _first_config(study)
    header = {
        STUDY_KEY: True,
        "methods": methods,
        "seeds": sorted({seed for _, seed, _ in runs}),
        "steps": config.steps if config is not None else 0,
        "preset": config.world.preset if config is not None else None,
        "episode_length": config.episode_length if config is not None else 100,
        "backend": "people at the page (ive play --study)",
        "left_out": left_out,
        "updated": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    jobs = [
        {"method": m, "seed": seed, "dir": str(path.relative_to(study.resolve())), "status": GIVEN, "error": "",
         "seconds": 0.0}
        for m, seed, path in runs
    ]  # fmt: skip
    summaries = summarize_runs(runs, methods)
    md, _ = write_tables(summaries, study, header, jobs)
    if summaries:
        from ive.compare.figures import plot_comparison  # matplotlib loads when a study is drawn

        plot_comparison(summaries, study)
    temporary = study / f".{COMPARISON_FILE}.{os.getpid()}.tmp"
    temporary.write_text(json.dumps({**header, "jobs": jobs}, indent=2) + "\n")
    temporary.replace(study / COMPARISON_FILE)
    return md


def _first_config(study: Path) -> ExploreConfig | None:
    for session in study_sessions(study):
        try:
            return ExploreConfig.load(session / CONFIG_FILE)
        except ConfigError:
            continue
    return None
