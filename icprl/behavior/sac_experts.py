"""Per-task SAC experts for Meta-World (appendices E-F), trained by Ray actors and cached on disk.

Each expert is Stable-Baselines3 SAC on one goal-hidden reach task. Every ``sac.eval_every`` steps
the deterministic policy is evaluated and the actor snapshotted; at the end the snapshots whose
measured return is closest to each of ``checkpoint_fractions`` of the converged (final) return are
kept as behavior policies. The converged policy and its twin critic give the advantage labels:
A*(s, a) ~ Q(s, a) - E_{a'~pi}[Q(s, a')], Q the minimum of the twin critics (appendix F).

An expert is written to ``<root>/<hash>/`` through a staging folder and committed with its manifest
last, so a rerun finds it (cache hit) and a killed actor leaves nothing that is read back.
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.logger import Logger

from icprl.config import MetaWorldConfig, SACConfig, config_hash, to_dict
from icprl.store import io, schema, storage
from icprl.tasks import metaworld_reach as mw

MODEL_FILE, ACTORS_FILE, HISTORY_FILE = "sac_final.zip", "actors.pt", "history.json"


# ------------------------------------------------------------------------------------ pure helpers
def choose_snapshots(returns: Sequence[float], reference: float, fractions: Sequence[float]) -> list[int]:
    """Index of the snapshot whose return is closest to ``f * reference``, for each fraction f
    (the earliest among ties)."""
    r = np.asarray(returns, dtype=np.float64)
    if r.size == 0:
        raise ValueError("no snapshots to choose from")
    return [int(np.argmin(np.abs(r - f * reference))) for f in fractions]


def converged_return(returns: Sequence[float], last: int = 3) -> float:
    """The converged return: the mean of the last ``last`` evaluations (one evaluation of SAC is noisy:
    measured here, one reach task went 1287 -> 1165 between two evaluations 2500 steps apart)."""
    if not returns:
        raise ValueError("no evaluations")
    return float(np.mean(returns[-last:]))


def has_converged(returns: Sequence[float], successes: Sequence[float], patience: int, tol: float) -> bool:
    """True when the last ``patience`` evaluations all succeeded and none improved the best earlier
    return by more than ``tol`` (relative). ``patience = 0`` never converges (fixed budget)."""
    if patience <= 0 or len(returns) <= patience:
        return False
    best_before = max(returns[:-patience])
    recent = returns[-patience:]
    return all(s >= 1.0 for s in successes[-patience:]) and max(recent) <= best_before * (1 + tol)


def critic_advantage(
    q: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    sample: Callable[[torch.Tensor], torch.Tensor],
    obs: torch.Tensor,
    actions: torch.Tensor,
    n_samples: int,
) -> torch.Tensor:
    """A(s, a) = Q(s, a) - mean_k Q(s, a'_k), a'_k = ``sample(s)`` drawn ``n_samples`` times.

    ``q(obs (N, o), act (N, d)) -> (N,)``; ``sample(obs (N, o)) -> (N, d)``; returns ``(N,)``.
    """
    if n_samples < 1:
        raise ValueError(f"advantage_samples must be >= 1, got {n_samples}")
    n = obs.shape[0]
    rep = obs.repeat(n_samples, 1)  # (k N, o), sample k of row i at k * N + i
    baseline = q(rep, sample(rep)).reshape(n_samples, n).mean(0)
    return q(obs, actions) - baseline


# ---------------------------------------------------------------------------------------- training
def expert_digest(m: MetaWorldConfig, task: np.ndarray) -> str:
    return config_hash(
        m.sac,
        {
            "env": m.env_name,
            "horizon": m.horizon,
            "task": [round(float(x), 10) for x in task],
            "fractions": list(m.checkpoint_fractions),
            "version": 1,
        },
    )


def evaluate_policy(predict: Callable[[np.ndarray], np.ndarray], env: Any) -> tuple[float, float]:
    """Return and success (1 if the task was solved at any step) of one episode."""
    obs, _ = env.reset(seed=0)
    ret, success, done = 0.0, 0.0, False
    while not done:
        obs, r, term, trunc, info = env.step(predict(obs))
        ret, success, done = ret + float(r), max(success, float(info.get("success", 0.0))), term or trunc
    return ret, success


def train_expert(
    m: MetaWorldConfig, task_id: int, task: np.ndarray, root: str | Path, progress: Callable[[str], None] = print
) -> Path | str:
    """Train (or find in the cache) the expert of one task; return its folder (a URI for an
    object-store ``root``: trained in a local staging folder, then uploaded)."""
    digest = expert_digest(m, task)
    final = io.final_dir(root, digest)
    if io.is_complete(final):
        progress(f"[expert task {task_id}] cache hit: {final}")
        return final
    sc: SACConfig = m.sac
    torch.set_num_threads(1)
    device = (
        "cuda" if sc.device == "auto" and torch.cuda.is_available() else ("cpu" if sc.device == "auto" else sc.device)
    )
    env, eval_env = mw.make_env(m.env_name, task, m.horizon), mw.make_env(m.env_name, task, m.horizon)
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=sc.learning_rate,
        buffer_size=sc.buffer_size,
        batch_size=sc.batch_size,
        learning_starts=sc.learning_starts,
        policy_kwargs={"net_arch": list(sc.net_arch)},
        seed=sc.seed,
        device=device,
        verbose=0,
    )
    # SB3 otherwise configures a logger on every learn() call, each making an empty /tmp/SB3-<time> folder
    model.set_logger(Logger(folder=None, output_formats=[]))
    predict = lambda o: model.predict(o, deterministic=True)[0]  # noqa: E731
    t0 = time.perf_counter()
    ret, succ = evaluate_policy(predict, eval_env)
    history = [{"step": 0, "return": ret, "success": succ, "seconds": 0.0}]
    snapshots = [copy.deepcopy(model.actor.state_dict())]
    steps = 0
    while steps < sc.max_steps:
        chunk = min(sc.eval_every, sc.max_steps - steps)
        model.learn(chunk, reset_num_timesteps=False)
        steps += chunk
        ret, succ = evaluate_policy(predict, eval_env)
        history.append({"step": steps, "return": ret, "success": succ, "seconds": time.perf_counter() - t0})
        snapshots.append(copy.deepcopy(model.actor.state_dict()))
        progress(
            f"[expert task {task_id}] step {steps}/{sc.max_steps} return {ret:.1f} success {succ:.0f} "
            f"({time.perf_counter() - t0:.0f}s, {steps / (time.perf_counter() - t0):.0f} steps/s)"
        )
        rets = [h["return"] for h in history]
        if has_converged(rets, [h["success"] for h in history], sc.converge_patience, sc.converge_tol):
            progress(f"[expert task {task_id}] converged at step {steps}")
            break
    reference = converged_return([h["return"] for h in history])
    chosen = choose_snapshots([h["return"] for h in history], reference, m.checkpoint_fractions)

    def write(tmp: Path) -> dict[str, int]:
        model.save(tmp / MODEL_FILE)
        actors = {f"{f:g}": snapshots[i] for f, i in zip(m.checkpoint_fractions, chosen, strict=True)}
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
            "train_seconds": round(time.perf_counter() - t0, 1),
            "converged_return": reference,
            "converged_success": float(np.mean([h["success"] for h in history[-3:]])),
            "checkpoints": {
                f"{f:g}": {"step": history[i]["step"], "return": history[i]["return"], "success": history[i]["success"]}
                for f, i in zip(m.checkpoint_fractions, chosen, strict=True)
            },
        }

    out = io.write_atomically(root, digest, write, manifest)
    env.close()
    eval_env.close()
    return out


def scratch_baseline(history: list[dict[str, float]], budget_steps: int) -> dict[str, float]:
    """SAC from scratch (section 7): the best evaluated snapshot within ``budget_steps`` of training."""
    within = [h for h in history if h["step"] <= budget_steps]
    if not within:
        raise ValueError(f"no SAC evaluation within {budget_steps} steps")
    best = max(within, key=lambda h: h["return"])
    return {"return": best["return"], "success": best["success"], "step": best["step"]}


# ------------------------------------------------------------------------------------------ using
@dataclass
class Expert:
    """A trained expert on CPU: its behavior snapshots, converged actor and twin critic."""

    path: Path
    manifest: dict[str, Any]
    model: Any
    actors: dict[str, Any]

    @classmethod
    def load(cls, path: str | Path) -> Expert:
        path = storage.local(path, last=io.MANIFEST)  # an object-store expert: this node's copy
        manifest = io.read_manifest(path)
        model = SAC.load(path / MODEL_FILE, device="cpu")
        actors = {}
        for frac, state in torch.load(path / ACTORS_FILE, map_location="cpu", weights_only=False).items():
            actor = copy.deepcopy(model.actor)
            actor.load_state_dict(state)
            actors[frac] = actor.eval()
        model.actor.eval()
        model.critic.eval()
        return cls(path, manifest, model, actors)

    def history(self) -> list[dict[str, float]]:
        return json.loads((self.path / HISTORY_FILE).read_text())

    @torch.no_grad()
    def sample(self, fraction: float | str, obs: np.ndarray) -> np.ndarray:
        """Stochastic actions ``(N, d)`` of the behavior snapshot at ``fraction``."""
        key = fraction if isinstance(fraction, str) else f"{fraction:g}"
        if key not in self.actors:
            raise KeyError(f"expert {self.path} has no checkpoint {key!r}; it has {sorted(self.actors)}")
        return self.actors[key](torch.as_tensor(obs, dtype=torch.float32), deterministic=False).numpy()

    @torch.no_grad()
    def sample_converged(self, obs: np.ndarray) -> np.ndarray:
        """Stochastic actions ``(N, d)`` of the converged policy."""
        return self.model.actor(torch.as_tensor(obs, dtype=torch.float32), deterministic=False).numpy()

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """The converged expert's deterministic actions ``(N, d)`` (DPT's optimal-action labels)."""
        return self.model.actor(torch.as_tensor(obs, dtype=torch.float32), deterministic=True).numpy()

    @torch.no_grad()
    def advantage(self, obs: np.ndarray, actions: np.ndarray, n_samples: int) -> np.ndarray:
        """A*(s, a) from the converged twin critic, the expectation over ``n_samples`` policy actions."""

        def q(o: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            return torch.min(torch.cat(self.model.critic(o, a), dim=1), dim=1).values

        def sample(o: torch.Tensor) -> torch.Tensor:
            return self.model.actor(o, deterministic=False)

        o = torch.as_tensor(obs, dtype=torch.float32)
        return critic_advantage(q, sample, o, torch.as_tensor(actions, dtype=torch.float32), n_samples).numpy()
