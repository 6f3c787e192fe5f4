"""What a run's world model believes about the episodes it learned from: per stored episode, the reward model's
error and the value it assigns, against what the episode actually returned. For a run that learns slower than the
published curves (a shortfall is a bug until shown otherwise), this separates a wrong reward model, a value that
does not follow the data, and data that has not reached the rewarded states yet.

    python benchmarks/diagnose.py RUN_DIR [--checkpoint PATH] [--episodes 20] [--csv OUT.csv]

Read-only (the run may be training: its files are read, never written). Uses the run's latest checkpoint
(``models/checkpoint.pt``, else ``models/final.pt``) and its saved replay buffer (``save_buffer=true``), on the
float32 eager path. Per episode (the last ``--episodes`` stored):

* ``return``: the episode's sum of rewards; ``steps``;
* ``reward_err``: mean |decoded reward prediction - reward| over its steps (the prediction for (z_t, a_t));
* ``q``: mean of Q(z_t, pi(z_t)) (the two-member average) over its rows;
* ``target``: mean over its steps of the bootstrapped discounted return r_t + g r_{t+1} + ... + g^(T-t) V(z_T), with
  V(z_T) = Q(z_T, pi(z_T)) at its last row (so a truncated episode is not counted as ending): what Q should be
  near if it follows this episode's data under the behaviour that collected it;
* ``q_last``: mean Q over the episode's last 50 rows (where a hovering or failing episode spends its time).

Then: the mean of each over the episodes with return at or above the median and below it.

``--planning SEED`` instead plays one evaluation episode (reset seed SEED, as ``evaluate`` resets episode i with
seed + i) with planning, and every ``--every`` agent steps compares two H-step action sequences from the current
state: the planner's plan (the action it executes, then the rest of its mean) and the policy prior's (the prior's
mean action, closed loop in the real environment). For each: the planner's value estimate (``model``: predicted
rewards plus discounted Q, averaged over 8 draws of the policy's terminal action) and what it really returns when
executed and then handed to the prior's mean (``real``: discounted, ``--handover`` agent steps, the environment's
state restored afterwards). Then the episode's return with planning and with the prior's mean alone from the same
initial state. A planner that rates its plan at least as high as the prior's, whose plan really does as well when
carried out, yet whose episode returns far less than the prior's, defers: executing only the first action and
replanning does not move the system the way the plan said. DMControl tasks (their physics state is saved and
restored).

``--dropout`` instead measures how much the Q-functions' dropout masks move their values at the states of the last
``--episodes`` stored episodes (``q_dropout=paper`` draws masks in TD targets and planning too; ``reference`` only
in the losses): per ensemble member, the std of the decoded Q over 16 mask draws, against mean |Q| (the target
network at the prior's actions, as in a TD target) and against the spread of Q between 64 uniformly random actions
at a state (the online network, as in planning, whose elites are ranked by it).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

COLUMNS = ("episode", "steps", "return", "reward_err", "q", "target", "q_last")


def load_agent(run: Path, checkpoint: Path | None, numerics: str = "eager"):
    """(agent, config) of a run's checkpoint (its model and Q scale; the optimizers start afresh).

    ``numerics``: ``"eager"`` (float32, no compile, no fused kernels: the reference's numerics, which the
    diagnostics here use so that what they see is the model and not the fast path) or ``"default"`` (the fast path
    this machine resolves to, as a fresh run here would train: for timing a trained model, as denormals.py does).
    """
    from tdmpc2 import checkpoint as ckpt_io
    from tdmpc2.agent import TDMPC2
    from tdmpc2.config import Config
    from tdmpc2.envs import make_env

    path = checkpoint or next((p for p in (run / "models" / "checkpoint.pt", run / "models" / "final.pt")
                               if p.is_file()), None)
    if path is None:
        raise SystemExit(f"{run} has no models/checkpoint.pt or models/final.pt")
    ckpt = ckpt_io.load_file(path)
    if numerics == "eager":
        cfg = Config.from_saved(ckpt["config"]).replace(compile=False, fused_kernels=False, dtype="float32",
                                                        device="cpu")
    elif numerics == "default":
        cfg = Config.from_saved(ckpt["config"]).replace(compile=None, fused_kernels=None, dtype="auto", device="cpu")
    else:
        raise ValueError(f"numerics={numerics!r}: 'eager' or 'default'")
    _, spec = make_env(cfg)
    agent = TDMPC2(cfg, spec)
    agent.model.load_state_dict(ckpt["agent"]["model"])
    agent.scale.load_state_dict(ckpt["agent"]["scale"])
    agent.model.eval()
    return agent, cfg


def stored(run: Path) -> tuple[dict[str, np.ndarray], list[tuple[int, int, int]], int]:
    """The buffer's fields (read-only maps), its episodes as (id, first row, rows) and its frame-stack depth."""
    from tdmpc2.carry import store_rows, stored_episodes

    store = run / "buffer"
    meta_path = store / "store.json"
    if not meta_path.is_file():
        raise SystemExit(f"{run} has no saved replay buffer (buffer/store.json): trained with save_buffer=false")
    meta = json.loads(meta_path.read_text())
    fields = {k: store_rows(store, meta, k) for k in meta["fields"]}
    episodes = sorted(stored_episodes(np.asarray(fields.pop("row_episode"))))
    return fields, episodes, int(meta.get("frames", 1))


def episode_obs(fields: dict[str, np.ndarray], start: int, n: int, frames: int):
    """(n, *obs) observations of an episode's rows (pixel stacks rebuilt from newest-frame storage)."""
    import torch

    from tdmpc2.buffer import _stack_frames

    obs = torch.from_numpy(np.array(fields["obs"][start:start + n]))
    if frames == 1:
        return obs if obs.dtype == torch.uint8 else obs.float()
    rows = torch.arange(n).view(n, 1)
    return _stack_frames(obs, rows, np.array([0]), frames)[:, 0]


def diagnose(run: Path, checkpoint: Path | None = None, episodes: int = 20) -> list[dict[str, float]]:
    """One row per episode (the last ``episodes`` stored), columns :data:`COLUMNS` (module docstring)."""
    import torch

    agent, _ = load_agent(run, checkpoint)
    model = agent.model
    model.Qs.train(False)  # one deterministic value per row, also for q_dropout=paper (masks in every evaluation)
    if not isinstance(agent.discount, float):
        raise SystemExit(f"{run} is a multitask run: diagnose reads single-task runs")
    gamma = agent.discount
    fields, eps, frames = stored(run)
    out = []
    torch.manual_seed(0)
    with torch.no_grad():
        for eid, start, n in eps[-episodes:]:
            if n < 2:
                continue
            z = model.encode(episode_obs(fields, start, n, frames))  # (n, L)
            a = torch.from_numpy(np.array(fields["action"][start + 1:start + n])).float()  # (n-1, A)
            r = np.array(fields["reward"][start + 1:start + n], dtype=np.float64).reshape(-1)  # (n-1,)
            pred = model.reward_value(z[:-1], a).squeeze(-1).double().numpy()
            pi, _ = model.pi(z)
            q = model.q_value(z, pi, reduce="avg").squeeze(-1).double().numpy()  # (n,)
            target = np.empty(n - 1)
            acc = q[-1]
            for t in range(n - 2, -1, -1):
                acc = r[t] + gamma * acc
                target[t] = acc
            out.append({"episode": eid, "steps": n - 1, "return": float(r.sum()),
                        "reward_err": float(np.abs(pred - r).mean()), "q": float(q.mean()),
                        "target": float(target.mean()), "q_last": float(q[-50:].mean())})
    return out


def _physics(env):
    """The dm_control physics under our wrappers, or None."""
    e = env
    for _ in range(16):
        for name in ("physics", "_physics"):
            if hasattr(e, name):
                return getattr(e, name)
        e = getattr(e, "env", None) or getattr(e, "_env", None)
        if e is None:
            return None
    return None


def planning(run: Path, seed: int, checkpoint: Path | None = None, every: int = 25, handover: int = 60,
             steps: int | None = None) -> dict:
    """The ``--planning`` comparison (module docstring): {"rows": [{step, plan_model, plan_real, prior_model,
    prior_real}, ...], "planned_return", "prior_return", "steps"}."""
    import torch

    from tdmpc2.envs import make_env
    from tdmpc2.runs import to_tensor

    agent, cfg = load_agent(run, checkpoint)
    if not isinstance(agent.discount, float):
        raise SystemExit(f"{run} is a multitask run: diagnose reads single-task runs")
    model, gamma, H = agent.model, agent.discount, cfg.horizon
    if cfg.obs != "state":
        raise SystemExit("--planning reads state-observation runs (a pixel observation stacks past frames)")
    env, _ = make_env(cfg, seed=seed)
    sim, _ = make_env(cfg, seed=seed)  # the branches run here: the episode's env is never stepped off its path
    physics, sim_physics = _physics(env), _physics(sim)
    if physics is None or sim_physics is None:
        raise SystemExit(f"{cfg.task}: --planning needs a DMControl task (it copies the physics state)")

    def branch():
        """``sim`` at the episode's current state: reset with the episode's seed (the same task draws, e.g. the
        target) and step counters at 0, then the episode's physics state copied over."""
        sim.reset(seed=seed)
        sim_physics.set_state(physics.get_state())
        sim_physics.forward()
        return sim

    def prior_mean(obs) -> np.ndarray:
        with torch.no_grad():
            return model.pi(model.encode(to_tensor(obs).unsqueeze(0)))[1]["mean"][0].numpy()

    def real(obs, seq: np.ndarray) -> float:
        """Discounted return of ``seq`` then the prior's mean for ``handover`` agent steps in total."""
        e, ret, disc = branch(), 0.0, 1.0
        for k in range(handover):
            obs, r, terminated, truncated, _ = e.step(seq[k] if k < len(seq) else prior_mean(obs))
            ret, disc = ret + disc * float(r), disc * gamma
            if terminated or truncated:
                break
        return ret

    def model_value(obs, seq: np.ndarray, draws: int = 8) -> float:
        with torch.no_grad():
            z = model.encode(to_tensor(obs).unsqueeze(0)).unsqueeze(1).expand(1, draws, -1)
            acts = torch.as_tensor(seq, dtype=torch.float32).view(H, 1, 1, -1).expand(H, 1, draws, -1)
            return float(agent.planner.estimate_value(model, z, acts.contiguous(), None, gamma).mean())

    def prior_sequence(obs) -> np.ndarray:
        """The prior mean's H actions, closed loop from the current state."""
        e, seq = branch(), []
        for _ in range(H):
            seq.append(prior_mean(obs))
            obs, *_ = e.step(seq[-1])
        return np.stack(seq)

    torch.manual_seed(0)
    limit = steps or 10**9
    obs, _ = env.reset(seed=seed)
    rows, planned, t, done = [], 0.0, 0, False
    while not done and t < limit:
        action = agent.act(to_tensor(obs).unsqueeze(0), t0=t == 0, eval_mode=True)[0].numpy()
        if t % every == every // 2:
            plan = agent.plan_mean[:, 0].numpy().copy()  # (H, A): this step's plan; its first action is executed
            plan[0] = action
            with torch.random.fork_rng():  # the comparison's draws leave the episode's random stream as it was
                prior = prior_sequence(obs)
                rows.append({"step": t, "plan_model": model_value(obs, plan), "plan_real": real(obs, plan),
                             "prior_model": model_value(obs, prior), "prior_real": real(obs, prior)})
        obs, r, terminated, truncated, _ = env.step(action)
        planned, t, done = planned + float(r), t + 1, terminated or truncated
    obs, _ = env.reset(seed=seed)
    prior_ret, k, done = 0.0, 0, False
    while not done and k < t:
        obs, r, terminated, truncated, _ = env.step(prior_mean(obs))
        prior_ret, k, done = prior_ret + float(r), k + 1, terminated or truncated
    return {"rows": rows, "planned_return": planned, "prior_return": prior_ret, "steps": t}


def planning_summary(res: dict) -> str:
    cols = ("step", "plan_model", "plan_real", "prior_model", "prior_real")
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(f"{r[c]:.0f}" if c == "step" else f"{r[c]:.1f}" for c in cols) + " |"
              for r in res["rows"]]
    lines.append(f"return over {res['steps']} agent steps: {res['planned_return']:.0f} with planning, "
                 f"{res['prior_return']:.0f} with the policy prior's mean alone")
    return "\n".join(lines)


def summary(rows: list[dict[str, float]]) -> str:
    """The rows as a table, then the means of the better and the worse half by return."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lines.append("| " + " | ".join(f"{r[c]:.0f}" if c in ("episode", "steps") else f"{r[c]:.3g}"
                                       for c in COLUMNS) + " |")
    if rows:
        med = float(np.median([r["return"] for r in rows]))
        for name, part in (("return >= median", [r for r in rows if r["return"] >= med]),
                           ("return < median", [r for r in rows if r["return"] < med])):
            if part:
                means = {c: np.mean([r[c] for r in part]) for c in COLUMNS[2:]}
                lines.append(f"{name} ({len(part)} episodes): " + ", ".join(f"{c} {v:.3g}" for c, v in means.items()))
    return "\n".join(lines)


def dropout_noise(run: Path, checkpoint: Path | None = None, episodes: int = 20, draws: int = 16,
                  actions: int = 64) -> dict[str, float]:
    """The measurements of ``--dropout`` (module docstring); Q values in the run's reward units."""
    import torch

    from tdmpc2 import math as tmath

    agent, cfg = load_agent(run, checkpoint)
    model = agent.model
    fields, eps, frames = stored(run)
    z = torch.cat([model.encode(episode_obs(fields, start, n, frames)) for _, start, n in eps[-episodes:]])
    every = torch.arange(cfg.num_q)

    def decoded(net: torch.nn.Module, target: bool, zz: torch.Tensor, aa: torch.Tensor, masks: bool) -> torch.Tensor:
        net.train(masks)  # the switch for this measurement only; a model's own setting is cfg.q_dropout
        return tmath.two_hot_inv(model.q_logits(zz, aa, target=target, members=every), model.bins)  # (Q, ..., 1)

    torch.manual_seed(0)
    with torch.no_grad():
        a_pi, _ = model.pi(z)
        t_off = decoded(model.target_Qs, True, z, a_pi, False)
        t_on = torch.stack([decoded(model.target_Qs, True, z, a_pi, True) for _ in range(draws)])
        zs = z[:: max(1, len(z) // 200)]  # up to 200 states for the action sweep
        zz = zs.unsqueeze(1).expand(-1, actions, -1)
        aa = torch.rand(len(zs), actions, agent.spec.action_dim) * 2 - 1
        p_off = decoded(model.Qs, False, zz, aa, False)  # (Q, S, actions, 1)
        p_on = torch.stack([decoded(model.Qs, False, zz, aa, True) for _ in range(draws)])
    return {
        "states": float(len(z)),
        "target_mean_abs_q": float(t_off.abs().mean()),
        "target_mask_std": float(t_on.std(0).mean()),
        "target_mask_mean_shift": float((t_on.mean(0) - t_off).mean()),
        "planning_action_spread": float(p_off.std(2).mean()),
        "planning_mask_std": float(p_on.std(0).mean()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="the run folder (work_dir)")
    p.add_argument("--checkpoint", type=Path, help="another checkpoint of the run (default: its latest)")
    p.add_argument("--episodes", type=int, default=20, help="the last N stored episodes")
    p.add_argument("--csv", type=Path, help="also write the rows here")
    p.add_argument("--planning", type=int, metavar="SEED", help="compare the planner's plans with the policy "
                   "prior's on one evaluation episode reset with this seed (see the module docstring)")
    p.add_argument("--every", type=int, default=25, help="--planning: agent steps between comparisons")
    p.add_argument("--handover", type=int, default=60, help="--planning: agent steps of each real return")
    p.add_argument("--dropout", action="store_true", help="measure how much Q dropout masks move Q values (see "
                   "the module docstring)")
    args = p.parse_args()
    if args.dropout:
        res = dropout_noise(args.run, args.checkpoint, args.episodes)
        print(json.dumps(res))
        print(f"target Q: mean |Q| {res['target_mean_abs_q']:.1f}, mask std {res['target_mask_std']:.2f} "
              f"({res['target_mask_std'] / res['target_mean_abs_q']:.2%}); planning: spread between random actions "
              f"{res['planning_action_spread']:.2f}, mask std {res['planning_mask_std']:.2f} "
              f"({res['planning_mask_std'] / res['planning_action_spread']:.0%} of it)")
        return
    if args.planning is not None:
        print(planning_summary(planning(args.run, args.planning, args.checkpoint, args.every, args.handover)))
        return
    rows = diagnose(args.run, args.checkpoint, args.episodes)
    print(summary(rows))
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(rows)


if __name__ == "__main__":
    main()
