"""The flags of ``jobs/full_sweep.py`` (argparse), parsed into a namespace that :mod:`icprl.app.cli`
checks and turns into the sweep's plan. A parse error raises :class:`UsageError` with argparse's one line
(naming the flag and the value) instead of exiting, so the caller prints it and exits with status 2.
"""

from __future__ import annotations

import argparse

from icprl import studies

PRESETS = ("smoke", "laptop", "paper")


class UsageError(ValueError):
    """A command-line input that cannot be run; its message is the one line the user sees."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(message)


def positive(text: str) -> int:
    """A count flag's value (argparse names the flag in front of the message)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1 or str(value) != text.strip():
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


def parser(doc: str | None = None) -> argparse.ArgumentParser:
    ap = _Parser(prog="full_sweep.py", description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="laptop", choices=PRESETS, help="default: laptop")
    ap.add_argument("--studies", default=",".join(studies.NAMES), help=f"comma-separated, from {list(studies.NAMES)}")
    ap.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS or a local Ray)")
    ap.add_argument("--num-cpus", type=positive, default=None, help="CPUs of the local Ray (default: all)")
    ap.add_argument("--tracking-uri", default=None, help="MLflow store or server (default: sqlite:///mlflow.db here)")
    ap.add_argument(
        "--storage",
        default=None,
        help="datasets, checkpoints, trial records and logs: a path or a bucket URI (default: ./icprl_store)",
    )
    ap.add_argument("--seeds", type=positive, default=None, help="number of pretraining seeds")
    ap.add_argument("--device", default=None, choices=["auto", "cpu", "cuda"])
    ap.add_argument(
        "--space", action="append", default=[], help="a tune_spaces/*.json file; its study runs the file's grid"
    )
    ap.add_argument("--ablation", default=None, help="run this grid of each --space file (e.g. lambda_nonpreferred)")
    add_set(ap, "train.lr=3e-4")
    ap.add_argument(
        "--check",
        action="store_true",
        help="the preset's per-task data and full-size models on a few tasks, 2 steps per fit: sizes, times and "
        "memory measured, the full preset extrapolated (docs/scale.md)",
    )
    ap.add_argument(
        "--from-run",
        default=None,
        metavar="RUN_ID",
        help="rerun the study of this MLflow run (a study, train or eval run) with the config it logged",
    )
    ap.add_argument(
        "--allow-code-change",
        action="store_true",
        help="with --from-run: rerun even when this checkout's commit is not the run's (or the run's tree was dirty)",
    )
    ap.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="FILE",
        help='a JSON file of settings ({"train.lr": 0.001, ...}, e.g. a search\'s best_config.json), applied as --set '
        "before the --set flags",
    )
    ap.add_argument(
        "--tune",
        default=None,
        metavar="SPACE.json",
        help="search the file's settings on the validation tasks (Optuna TPE; ASHA where the losses compare), "
        "write the best config",
    )
    ap.add_argument(
        "--metric", default=None, help="with --tune: the validation metric (val_return; bandits val_weak_regret)"
    )
    ap.add_argument("--num-samples", type=positive, default=8, help="with --tune: configs to try (default 8)")
    ap.add_argument(
        "--dataset",
        default=None,
        metavar="FOLDER",
        help="pretrain and deploy on your own preference data: a folder of Parquet files in the study's schema "
        "(docs/datasets.md; darkroom_iprl, darkroom_tprl, dueling_bandit), with one --studies",
    )
    ap.add_argument(
        "--eval-split",
        default=None,
        choices=("test", "validation"),
        help="deploy and report on the held-out tasks (default) or the validation ones, to choose settings "
        "(eval.split; darkroom_iprl, darkroom_tprl, metaworld_iprl and the online studies)",
    )
    ap.add_argument("--resume", action="store_true", help="reuse the trials and fits a killed run finished")
    ap.add_argument("--dry-run", action="store_true", help="print the plan and the estimated time, start nothing")
    ap.add_argument(
        "--show-config",
        action="store_true",
        help="print every setting of the preset (and --set's) for the chosen studies, in --set's form, and exit",
    )
    ap.add_argument("--verbose", action="store_true", help="print Ray's own output too (default: to the log file)")
    return ap


def add_set(ap: argparse.ArgumentParser, example: str) -> None:
    """``--set KEY=VALUE`` (repeatable) into ``args.sets``, parsed later by :func:`icprl.config.settings.apply`."""
    ap.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override one config field, e.g. --set {example} (repeatable; fields: icprl/config/schema.py, "
        "common.py, sac.py)",
    )
