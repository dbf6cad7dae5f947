"""``python -m icprl.app.label_quality --dataset DIR``: how often a Meta-World I-PRL dataset's labels
agree with the true return difference of the two actions, and how often they prefer the action nearer
the converged expert's own (in the arm's xyz; :mod:`icprl.datasets.mw_labels`; every step of the sampled
contexts), per split and context quality, on the validation tasks by default (never used to choose
anything on held-out ones).

The dataset is a folder ``<storage>/datasets/<digest>`` written by the ``metaworld_iprl`` study; its
experts are read from ``<storage>/experts``."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pyarrow.dataset as pads
from rich.console import Console
from rich.table import Table

from icprl.behavior.expert import Expert
from icprl.datasets import metaworld as mwdata
from icprl.datasets import mw_labels
from icprl.store import io, schema
from icprl.tasks import metaworld_reach as mw

SPLITS = {"validation": ("val", "val_eval"), "test": ("test",)}
COLUMNS = ("task_id", "context_idx", "quality", "obs", "action", "action_a", "action_b", "label")


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    ap = argparse.ArgumentParser(prog="python -m icprl.app.label_quality", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True, help="a metaworld_iprl dataset folder (<storage>/datasets/<digest>)")
    ap.add_argument("--split", default="validation", choices=sorted(SPLITS), help="validation (default) or test tasks")
    ap.add_argument("--contexts", type=int, default=4, help="contexts per task and quality (default 4)")
    ap.add_argument("--steps", type=int, default=8, help="pairs per context, at random steps (default 8)")
    ap.add_argument("--tie", type=float, default=1.0, help="a return difference at most this is a tie (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    path = Path(args.dataset)
    manifest = io.read_manifest(path)  # a clear error for a folder that is not a dataset
    if manifest.get("study") != "metaworld_iprl":
        raise SystemExit(f"{path}: a {manifest.get('study')!r} dataset; label_quality reads metaworld_iprl ones")
    m = manifest["metaworld"]
    experts_root = path.parent.parent / "experts"
    tasks = mw.task_vectors(m["env_name"], m["n_tasks"], m["split_seed"])  # float64, as generated
    rng = np.random.default_rng(args.seed)
    files = sorted(str(f) for f in (path / mwdata.TABLE).glob("*.parquet"))
    found: dict[str, dict[str, list[np.ndarray]]] = {}
    for split in SPLITS[args.split]:
        tab = pads.dataset(files, format="parquet").to_table(
            filter=pads.field("split") == split, columns=[*COLUMNS, schema.CLEAN_LABEL]
        )
        if tab.num_rows == 0:
            raise SystemExit(f"{path}: no rows in split {split!r} (a dataset from before validation contexts?)")
        col = {n: schema.column_numpy(tab, n) for n in (*COLUMNS, schema.CLEAN_LABEL)}
        for t in sorted(set(col["task_id"].tolist())):
            expert = Expert.load(experts_root / manifest["experts"][str(t)])
            for q in sorted(set(col["quality"][col["task_id"] == t].tolist())):
                rows = np.flatnonzero((col["task_id"] == t) & (col["quality"] == q))[: args.contexts]
                for r in rows:
                    row = {n: np.asarray(col[n][r], np.float32) for n in ("obs", "action", "action_a", "action_b")}
                    times = sorted(rng.choice(m["horizon"], size=min(args.steps, m["horizon"]), replace=False))
                    disc, plain, err = mw_labels.branch_returns(
                        expert, m["env_name"], tasks[t], m["horizon"], row, times, 0.99
                    )
                    if err > 1e-3:
                        raise SystemExit(f"{path}: task {t} context {r}: the replay left the recorded states ({err:g})")
                    keys = ("label", "clean", "disc", "plain", "all_label", "all_clean", "a", "b", "star")
                    g = found.setdefault(f"{split} {q}", {k: [] for k in keys})
                    g["label"].append(col["label"][r][times])
                    g["clean"].append(col[schema.CLEAN_LABEL][r][times])
                    g["disc"].append(disc)
                    g["plain"].append(plain)
                    g["all_label"].append(col["label"][r])
                    g["all_clean"].append(col[schema.CLEAN_LABEL][r])
                    g["a"].append(row["action_a"])
                    g["b"].append(row["action_b"])
                    g["star"].append(expert.act(row["obs"]))
    out: dict[str, dict[str, float]] = {}
    table = Table(title=f"I-PRL label quality, {path.name} ({args.split} tasks)")
    for c in (
        "split quality", "pairs", "ties", "critic vs discounted", "critic vs return", "teacher vs return",
        "steps", "critic: nearer expert", "(wider half)", "teacher: nearer expert",
    ):  # fmt: skip
        table.add_column(c)
    for key, g in found.items():
        label, clean = np.concatenate(g["label"]), np.concatenate(g["clean"])
        disc, plain = np.concatenate(g["disc"]), np.concatenate(g["plain"])
        critic_disc = mw_labels.agreement(clean, disc, args.tie)
        critic = mw_labels.agreement(clean, plain, args.tie)
        teacher = mw_labels.agreement(label, plain, args.tie)
        # the arm's xyz only: the gripper entry, which reach ignores, would decide "nearer" by a command
        # the critic is indifferent to
        a, b, star = (np.concatenate(g[k])[..., mw.ARM] for k in ("a", "b", "star"))
        near_critic = mw_labels.nearer_expert(np.concatenate(g["all_clean"]), a, b, star)
        near_teacher = mw_labels.nearer_expert(np.concatenate(g["all_label"]), a, b, star)
        out[key] = {
            "pairs": critic["pairs"], "ties": critic["ties"], "critic_vs_discounted": critic_disc["agreement"],
            "critic_vs_return": critic["agreement"], "teacher_vs_return": teacher["agreement"],
            "mean_abs_difference": critic["mean_abs_difference"], "steps": near_critic["pairs"],
            "critic_nearer_expert": near_critic["agreement"],
            "critic_nearer_expert_wide": near_critic["agreement_wide"],
            "teacher_nearer_expert": near_teacher["agreement"],
        }  # fmt: skip
        r = out[key]
        table.add_row(
            key, f"{r['pairs']:.0f}", f"{r['ties']:.2f}", f"{r['critic_vs_discounted']:.3f}",
            f"{r['critic_vs_return']:.3f}", f"{r['teacher_vs_return']:.3f}", f"{r['steps']:.0f}",
            f"{r['critic_nearer_expert']:.3f}", f"{r['critic_nearer_expert_wide']:.3f}",
            f"{r['teacher_nearer_expert']:.3f}",
        )  # fmt: skip
    console = Console()
    (console if console.is_terminal else Console(width=180)).print(table)  # a log's table, not squeezed to 80
    return out


if __name__ == "__main__":
    main()
