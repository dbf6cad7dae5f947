"""Per-task SAC experts for Meta-World (appendices E-F), trained by Ray actors and cached on disk.

Each expert is Stable-Baselines3 SAC on one goal-hidden reach task. Every ``sac.eval_every`` steps
(every ``sac.dense_eval_every`` early on) the stochastic policy is evaluated over ``sac.eval_episodes``
episodes and the actor snapshotted; at the end the trained snapshots whose mean return is closest to
each of ``checkpoint_fractions`` of the converged return (the last three evaluations') are kept as
behavior policies. Where the return jumped past a target between two evaluations (a snapshot further
than ``sac.refine_tol`` from its fraction), training branches from the evaluation before the jump
and is evaluated every ``sac.refine_every`` steps until it passes the target; the closest policy is
kept. The converged policy and its twin critic give the advantage labels:
A*(s, a) ~ Q(s, a) - E_{a'~pi}[Q(s, a')], Q the minimum of the twin critics (appendix F).

An expert is written to ``<root>/<hash>/`` through a staging folder and committed with its manifest
last, so a rerun finds it (cache hit) and a killed actor leaves nothing that is read back. What the
datasets use of a trained expert (:class:`Expert`, loaded from that folder) is :mod:`.expert`.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from icprl.behavior.expert import ACTORS_FILE, HISTORY_FILE, MODEL_FILE
from icprl.behavior.sac_schedule import (
    best_attempt,
    best_window_end,
    branch_points,
    choose_snapshots,
    converged_return,
    eval_steps,
    has_converged,
    learning_rate_at,
    needs_retry,
)
from icprl.config import MetaWorldConfig, SACConfig, config_hash, to_dict
from icprl.store import io, schema, storage
from icprl.tasks import metaworld_reach as mw

if TYPE_CHECKING:  # SB3 (with pandas: 0.7 s) loads where an expert trains or loads, not with the studies
    from stable_baselines3 import SAC


def _sac_state(model: SAC) -> dict[str, Any]:
    """Everything SAC's updates read besides the replay buffer: networks, optimizers, the entropy
    coefficient and the step counters (a copy, on the model's device)."""
    dicts, variables = model._get_torch_save_params()
    get = lambda name: _attr(model, name)  # noqa: E731
    return {
        "dicts": {n: copy.deepcopy(get(n).state_dict()) for n in dicts},
        "variables": {n: get(n).detach().clone() for n in variables},
        "num_timesteps": model.num_timesteps,
        "n_updates": model._n_updates,
    }


def _restore_sac_state(model: SAC, state: dict[str, Any], rewind: bool = True) -> None:
    """Put ``model`` back to ``state`` (from ``_sac_state``), its replay buffer cut to the
    transitions collected by then, its environment to be reset on the next ``learn``. ``rewind=False``:
    the networks and counters only (nothing trains after), whatever the buffer holds."""
    for n, d in state["dicts"].items():
        _attr(model, n).load_state_dict(d)
    with torch.no_grad():
        for n, v in state["variables"].items():
            _attr(model, n).copy_(v)
    buffer = model.replay_buffer
    if not rewind:
        model.num_timesteps, model._n_updates = state["num_timesteps"], state["n_updates"]
        return
    if buffer.full or model.n_envs != 1:
        raise RuntimeError("snapshot refinement needs one environment and a replay buffer that never wrapped")
    model.num_timesteps = buffer.pos = state["num_timesteps"]
    model._n_updates = state["n_updates"]
    model._last_obs = None  # learn() resets the environment


def _attr(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


# ---------------------------------------------------------------------------------------- training
def attempt_config(m: MetaWorldConfig, k: int) -> MetaWorldConfig:
    """The settings of attempt ``k`` of an expert: the seed ``sac.seed + k`` and no retries of its own, so
    attempt 0 is the expert of the same settings without ``sac.retries``."""
    return dataclasses.replace(m, sac=dataclasses.replace(m.sac, seed=m.sac.seed + k, retries=0))


def expert_digest(m: MetaWorldConfig, task: np.ndarray, attempt: int = 0) -> str:
    """The cache key of one attempt (default the first) at an expert of ``task``."""
    return config_hash(
        attempt_config(m, attempt).sac,
        {
            "env": m.env_name,
            "horizon": m.horizon,
            "task": [round(float(x), 10) for x in task],
            "fractions": list(m.checkpoint_fractions),
            # 2: snapshots by stochastic returns, none before learning starts; 3: refined; 4: best window
            "version": 4,
        },
    )


Attempts = list[tuple[Path | str, dict[str, Any]]]
"""An expert's attempts so far: each one's folder and manifest."""


def _attempts(
    m: MetaWorldConfig,
    one: Callable[[int], Path | str | None],
    missed: Callable[[int, float], None] = lambda k, success: None,
) -> Attempts | None:
    """The attempts an expert needs: attempt 0, then the next while the last missed
    ``sac.converge_success``, up to ``sac.retries`` more. ``one(k)`` gives attempt k's folder (None: not
    there, and so neither is the expert); ``missed(k, success)`` hears of each miss that is retried."""
    done: Attempts = []
    for k in range(m.sac.retries + 1):
        path = one(k)
        if path is None:
            return None
        done.append((path, io.read_manifest(path)))
        success = done[-1][1]["converged_success"]
        if not needs_retry(success, m.sac.converge_success):
            break
        if k < m.sac.retries:
            missed(k, success)
    return done


def _kept(done: Attempts) -> tuple[Path | str, dict[str, Any]]:
    k = best_attempt([e["converged_success"] for _, e in done], [e["converged_return"] for _, e in done])
    return done[k]


def cached_expert(m: MetaWorldConfig, task: np.ndarray, root: str | Path) -> Path | str | None:
    """The folder of ``task``'s expert where every attempt it needs is in the cache under ``root``
    (attempt 0, and each retry after one that missed ``sac.converge_success``), else None."""

    def one(k: int) -> Path | str | None:
        final = io.final_dir(root, expert_digest(m, task, k))
        return final if io.is_complete(final) else None

    done = _attempts(m, one)
    return None if done is None else _kept(done)[0]


def stored_experts(m: MetaWorldConfig, tasks: np.ndarray, store: str) -> dict[int, str] | None:
    """Every task's expert folder under ``<store>/experts`` as :func:`cached_expert` takes it (a retry's
    where attempt 0 missed the bar: its digest is not the config's alone), or None unless all are there."""
    root = storage.join(storage.root(store), "experts")
    found = {t: cached_expert(m, task, root) for t, task in enumerate(tasks)}
    return None if any(f is None for f in found.values()) else {t: str(f) for t, f in found.items()}


def first_attempt(m: MetaWorldConfig, expert: dict[str, Any]) -> Path | str:
    """The folder of attempt 0 of an expert (``expert``: its manifest with its folder as ``path``), the
    SAC-from-scratch baseline's run: a retry is kept for its success, which would flatter SAC."""
    path = expert["path"]
    if expert["sac"]["seed"] == m.sac.seed:
        return path
    root = path.rsplit("/", 1)[0] if storage.is_uri(path) else Path(path).parent
    first = io.final_dir(root, expert_digest(m, np.asarray(expert["task"])))
    if not io.is_complete(first):
        raise FileNotFoundError(f"{path} is a retry with seed {expert['sac']['seed']}; its attempt 0 {first} is gone")
    return first


def train_expert(
    m: MetaWorldConfig, task_id: int, task: np.ndarray, root: str | Path, progress: Callable[[str], None] = print
) -> Path | str:
    """Train (or find in the cache) the expert of one task: attempt 0, then up to ``sac.retries`` more
    with the next seeds while the last one missed ``sac.converge_success``; return the kept attempt's
    folder (a URI for an object-store ``root``: trained in a local staging folder, then uploaded)."""

    def missed(k: int, success: float) -> None:
        progress(
            f"[expert task {task_id}] success {success:.2f} is below sac.converge_success = "
            f"{m.sac.converge_success:g}: training again from scratch with seed {m.sac.seed + k + 1}"
        )

    done = _attempts(m, lambda k: _train_attempt(attempt_config(m, k), task_id, task, root, progress), missed)
    assert done is not None  # training gives every attempt a folder
    kept, e = _kept(done)
    if len(done) > 1:
        progress(
            f"[expert task {task_id}] keeping the attempt with seed {e['sac']['seed']} of {len(done)} "
            f"(success {e['converged_success']:.2f}, return {e['converged_return']:.1f})"
        )
    return kept


def _train_attempt(
    m: MetaWorldConfig, task_id: int, task: np.ndarray, root: str | Path, progress: Callable[[str], None]
) -> Path | str:
    """Train (or find in the cache) one attempt: ``m`` is :func:`attempt_config`'s."""
    digest = expert_digest(m, task)
    final = io.final_dir(root, digest)
    if io.is_complete(final):
        progress(f"[expert task {task_id}] cache hit: {final}")
        return final
    sc: SACConfig = m.sac
    problem = sc.problem()  # found before training, not after it
    if problem:
        raise ValueError(problem)
    torch.set_num_threads(1)
    device = (
        "cuda" if sc.device == "auto" and torch.cuda.is_available() else ("cpu" if sc.device == "auto" else sc.device)
    )
    env = mw.make_env(m.env_name, task, m.horizon)
    eval_envs = [mw.make_env(m.env_name, task, m.horizon) for _ in range(sc.eval_episodes)]
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.utils import ConstantSchedule

    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=sc.learning_rate,
        buffer_size=sc.buffer_size,
        batch_size=sc.batch_size,
        learning_starts=sc.learning_starts,
        train_freq=sc.train_freq,
        gradient_steps=sc.gradient_steps,
        policy_kwargs={"net_arch": list(sc.net_arch), "optimizer_kwargs": {"fused": sc.fused_adam}},
        seed=sc.seed,
        device=device,
        verbose=0,
    )
    # SB3 otherwise configures a logger on every learn() call, each making an empty /tmp/SB3-<time> folder
    model.set_logger(Logger(folder=None, output_formats=[]))

    def learn(n: int) -> None:
        """``n`` more environment steps at the learning rate of the step they start from."""
        if sc.final_learning_rate > 0:  # what SB3's train() sets its optimizers to
            lr = learning_rate_at(sc.learning_rate, sc.final_learning_rate, model.num_timesteps, sc.max_steps)
            model.lr_schedule = ConstantSchedule(lr)
        model.learn(n, reset_num_timesteps=False)

    @torch.no_grad()
    def measure(step: int, seconds: float) -> dict[str, float]:
        """The stochastic policy over ``eval_episodes`` episodes (what a behavior snapshot is: contexts
        sample it) and the deterministic one over one (reach-v3 is deterministic given its task)."""
        model.actor.eval()
        act = lambda o, det: model.actor(torch.as_tensor(o, device=model.device), deterministic=det).cpu().numpy()  # noqa: E731
        ret, succ = mw.episodes(lambda o: act(o, False), eval_envs)
        det_ret, det_succ = mw.episodes(lambda o: act(o, True), eval_envs[:1])
        model.actor.train()
        return {
            "step": step, "return": float(ret.mean()), "success": float(succ.mean()),
            "det_return": float(det_ret[0]), "det_success": float(det_succ[0]), "seconds": seconds,
        }  # fmt: skip

    t0 = time.perf_counter()
    history = [measure(0, 0.0)]
    snapshots = [copy.deepcopy(model.actor.state_dict())]
    # full SAC states to branch from where the return jumps past a snapshot's target, and to go back to
    # the best window of a run that never converges
    keep_states = sc.refine_every > 0 or (sc.best_window > 0 and sc.converge_patience > 0)
    states = [_sac_state(model) if keep_states else None]
    converged = False
    steps = 0
    for target in eval_steps(sc.max_steps, sc.eval_every, sc.dense_eval_every, sc.dense_eval_until):
        learn(target - steps)
        steps = target
        history.append(measure(steps, time.perf_counter() - t0))
        snapshots.append(copy.deepcopy(model.actor.state_dict()))
        states.append(_sac_state(model) if keep_states else None)
        h = history[-1]
        progress(
            f"[expert task {task_id}] step {steps}/{sc.max_steps} return {h['return']:.1f} success {h['success']:.1f} "
            f"({time.perf_counter() - t0:.0f}s, {steps / (time.perf_counter() - t0):.0f} steps/s)"
        )
        rets, succs = [h["return"] for h in history], [h["success"] for h in history]
        patience = sc.converge_patience if steps >= sc.converge_min_steps else 0
        if has_converged(rets, succs, patience, sc.converge_tol, sc.converge_success):
            progress(f"[expert task {task_id}] converged at step {steps}")
            converged = True
            break
    # behavior snapshots are trained policies: none from before SAC's first update
    trained = [i for i, h in enumerate(history) if h["step"] > sc.learning_starts] or [len(history) - 1]
    keep, window = len(history) - 1, 3
    best_window = not converged and sc.converge_patience > 0 and sc.best_window > 0
    if best_window:
        # never converged: the networks at the end of the best window, which is the expert from here on
        window = sc.best_window
        keep = best_window_end([h["return"] for h in history], [h["success"] for h in history], trained[0], window)
        if keep < len(history) - 1:
            _restore_sac_state(model, states[keep], rewind=False)
    kept = history[: keep + 1]  # the evaluations up to the kept networks: the reference and the snapshots
    reference = converged_return([h["return"] for h in kept], last=window)
    success = float(np.mean([h["success"] for h in kept[-window:]]))
    if best_window:
        progress(
            f"[expert task {task_id}] not converged by step {steps}: keeping step {history[keep]['step']}, the end "
            f"of the best {window} evaluations in a row (success {success:.2f})"
        )
    trained = [i for i in trained if i <= keep] or [keep]
    picked = choose_snapshots([history[i]["return"] for i in trained], reference, m.checkpoint_fractions)
    chosen = [trained[i] for i in picked]
    # picks: per fraction, (its evaluation, its actor, the step it branched from or None)
    picks = [(history[i], snapshots[i], None) for i in chosen]
    if sc.refine_every > 0:
        final = _sac_state(model)
        plan = branch_points(
            [h["return"] for h in kept], trained, chosen, reference, m.checkpoint_fractions, sc.refine_tol
        )
        for k, (f, span) in enumerate(zip(m.checkpoint_fractions, plan, strict=True)):
            if span is None:
                continue
            start, end = span
            target = f * reference
            _restore_sac_state(model, states[start])
            at, candidates = history[start]["step"], [picks[k]]
            while at < history[end]["step"]:
                learn(min(sc.refine_every, history[end]["step"] - at))
                at = model.num_timesteps
                h = measure(at, time.perf_counter() - t0)
                if at > sc.learning_starts:
                    candidates.append((h, copy.deepcopy(model.actor.state_dict()), history[start]["step"]))
                if h["return"] >= target:
                    break
            picks[k] = min(candidates, key=lambda c: abs(c[0]["return"] - target))
            progress(
                f"[expert task {task_id}] snapshot {f:g}: {history[chosen[k]]['return'] / reference:.0%} at step "
                f"{history[chosen[k]]['step']}; branched from step {history[start]['step']} every "
                f"{sc.refine_every}: {picks[k][0]['return'] / reference:.0%} at step {picks[k][0]['step']}"
            )
        _restore_sac_state(model, final)  # the converged networks are what is saved (the buffer is not)

    def write(tmp: Path) -> dict[str, int]:
        model.save(tmp / MODEL_FILE)
        actors = {f"{f:g}": actor for f, (_, actor, _) in zip(m.checkpoint_fractions, picks, strict=True)}
        torch.save(actors, tmp / ACTORS_FILE)
        (tmp / HISTORY_FILE).write_text(json.dumps(history))
        return {}

    def manifest(_: dict[str, int], seconds: float) -> dict[str, Any]:
        return {
            "schema_version": schema.SCHEMA_VERSION,
            "kind": "sac_expert",
            "hash": digest,
            "task_id": task_id,
            "task": [float(x) for x in task],
            "sac": to_dict(sc),
            "steps": steps,
            "kept_step": history[keep]["step"],  # the networks saved: the last, or the best window's end
            "converged": converged,
            "train_seconds": round(time.perf_counter() - t0, 1),
            "converged_return": reference,
            "converged_success": success,
            "checkpoints": {
                f"{f:g}": {
                    "step": h["step"],
                    "return": h["return"],
                    "success": h["success"],
                    "fraction": h["return"] / reference if reference else float("nan"),
                    "branched_from": branched,
                }  # fmt: skip
                for f, (h, _, branched) in zip(m.checkpoint_fractions, picks, strict=True)
            },
        }

    out = io.write_atomically(root, digest, write, manifest)
    for e in (env, *eval_envs):
        e.close()
    return out


def kept_step(manifest: dict[str, Any]) -> int:
    """The step of an expert's saved networks: its last, or the end of its best window where it never
    converged (manifests from before the best window have no ``kept_step``: their last)."""
    return int(manifest.get("kept_step", manifest["steps"]))


def scratch_baseline(history: list[dict[str, float]], budget_steps: int) -> dict[str, float]:
    """SAC from scratch (section 7): the best evaluated snapshot within ``budget_steps`` of training."""
    within = [h for h in history if h["step"] <= budget_steps]
    if not within:
        raise ValueError(f"no SAC evaluation within {budget_steps} steps")
    best = max(within, key=lambda h: h["return"])
    return {"return": best["return"], "success": best["success"], "step": best["step"]}
