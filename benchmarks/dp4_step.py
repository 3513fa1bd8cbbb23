"""DP4 vs DP3: training-step time and inference latency, as ratios measured in the same run.

Both agents get the same real Adroit-hammer observations (one env rollout with random actions, at the recipe's
84x84 images and 512-point xyzrgb cloud), the same batch and the same UNet preset; DP3 reads the same cloud
(xyz only, like DP4's local encoder). A training step = loss forward + backward + AdamW step. DP4 is timed twice:
before ``dynamics_start_step`` (3D loss only) and after it (3D + 4D). Inference = ``predict_action`` on one
window (DDIM, eval mode), where DP4 should equal DP3 up to the voxel encoder's pooled branch. Reps of the agents
are interleaved and medians reported, wall and process-CPU time (the steadier one on a shared machine).

    python benchmarks/dp4_step.py                       # quick preset, batch 32
    python benchmarks/dp4_step.py --set voxel_resolution=20 render_size=[48,48]
    python benchmarks/dp4_step.py --preset paper --device cuda --batch 32
"""

from __future__ import annotations

import argparse
import ast
import statistics
import time

import torch
from tensordict import TensorDict

from agents.dp3 import DP3Config, make_dp3_agent
from agents.dp4 import DP4Config, make_dp4_agent
from envs.tasks import get_task

TASK = "adroit/hammer"
KEYS = ("agent_pos", "point_cloud", "pixels", "depth", "intrinsics", "extrinsics")


def rollout_frames(frames: int, image_size: int, num_points: int) -> dict[str, torch.Tensor]:
    from envs import make_env

    env = make_env(TASK, image_size=(image_size, image_size), num_points=num_points, seed=0)
    try:
        td = env.reset()
        out = [td.select(*KEYS).clone()]
        for _ in range(frames - 1):
            td = env.rand_step(td)["next"]
            out.append(td.select(*KEYS).clone())
    finally:
        env.close()
    return {k: torch.stack([f[k] for f in out]) for k in KEYS}


def make_batch(frames: dict, b: int, to: int, tp: int, action_dim: int, device) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    n = frames["agent_pos"].shape[0]
    starts = torch.randint(0, n - to, (b,), generator=g)
    obs = {k: torch.stack([v[s:s + to] for s in starts]) for k, v in frames.items()}
    nxt = {k: torch.stack([v[s + to] for s in starts]) for k, v in frames.items() if k != "agent_pos"}
    return TensorDict({
        "obs": TensorDict(obs, [b]), "next_obs": TensorDict(nxt, [b]),
        "action": torch.rand(b, tp, action_dim, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(b, tp, dtype=torch.bool), "next_is_pad": torch.zeros(b, dtype=torch.bool),
    }, [b]).to(device)


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, device) -> tuple[float, float]:
    sync(device)
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    sync(device)
    return time.perf_counter() - w0, time.process_time() - c0


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=("quick", "paper"), default="quick")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--reps", type=int, default=5, help="timed training steps per agent (after 2 warm-up steps)")
    p.add_argument("--latency-reps", type=int, default=10)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="DP4Config overrides, e.g. voxel_resolution=20 render_size=[48,48]")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    overrides = {k: ast.literal_eval(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    dp4_cfg = getattr(DP4Config, args.preset)(**overrides)
    dp3_cfg = getattr(DP3Config, args.preset)()
    frames = rollout_frames(12, 84, 512)
    action_dim = get_task(TASK).action_dim
    shapes = {k: tuple(v.shape[1:]) for k, v in frames.items()}
    fit = {"agent_pos": frames["agent_pos"], "point_cloud": frames["point_cloud"],
           "action": torch.rand(64, action_dim) * 2 - 1}
    torch.manual_seed(0)
    dp3, dp3_loss = make_dp3_agent(dp3_cfg, shapes, action_dim)
    dp4, dp4_loss = make_dp4_agent(dp4_cfg, shapes, action_dim, get_task(TASK).workspace_box)
    agents = {}
    for name, (policy, loss) in {"dp3": (dp3, dp3_loss), "dp4": (dp4, dp4_loss)}.items():
        policy.fit_normalizers(fit)
        policy.to(device)
        loss.to(device)
        params = list({id(q): q for q in [*policy.parameters(), *loss.parameters()]}.values())
        agents[name] = (policy, loss, torch.optim.AdamW(params, lr=1e-4))
    batch = make_batch(frames, args.batch, dp4_cfg.n_obs_steps, dp4_cfg.horizon, action_dim, device)

    def train_step(name: str, step: int):
        policy, loss, opt = agents[name]
        policy.train()
        loss.train()
        if hasattr(loss, "set_step"):
            loss.set_step(step)
        out = loss(batch.clone(False))
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()

    start = dp4_cfg.dynamics_start_step
    variants = {"dp3": ("dp3", 0), "dp4_3d": ("dp4", 0), "dp4_3d4d": ("dp4", start)}
    for name, (agent, step) in variants.items():  # warm-up
        for _ in range(2):
            train_step(agent, step)
    times = {v: [] for v in variants}
    for _ in range(args.reps):  # interleaved
        for name, (agent, step) in variants.items():
            times[name].append(timed(lambda a=agent, s=step: train_step(a, s), device))

    obs = batch[:1]["obs"]
    lat = {"dp3": [], "dp4": []}
    with torch.no_grad():
        for name in lat:
            agents[name][0].eval()
            agents[name][0].predict_action(obs)
        for _ in range(args.latency_reps):
            for name in lat:  # noqa: PLC0206
                lat[name].append(timed(lambda n=name: agents[n][0].predict_action(obs), device))

    def med(xs, i):
        return statistics.median(x[i] for x in xs)

    print(f"{args.preset} preset, batch {args.batch}, device {device}, {args.threads} thread(s); medians of "
          f"{args.reps} steps / {args.latency_reps} chunks; DP4 grid {dp4_cfg.voxel_resolution}^3, "
          f"{dp4_cfg.render_subbatch} renders of {dp4_cfg.render_size} per step")
    print(f"{'':28s} {'wall':>9s} {'cpu':>9s} {'wall/DP3':>9s} {'cpu/DP3':>9s}")
    result = {}
    rows = [("train step DP3", times["dp3"], times["dp3"]),
            ("train step DP4 (3D)", times["dp4_3d"], times["dp3"]),
            ("train step DP4 (3D + 4D)", times["dp4_3d4d"], times["dp3"]),
            ("inference chunk DP3", lat["dp3"], lat["dp3"]),
            ("inference chunk DP4", lat["dp4"], lat["dp3"])]
    for label, xs, ref in rows:
        w, c = med(xs, 0), med(xs, 1)
        rw, rc = w / med(ref, 0), c / med(ref, 1)
        result[label] = {"wall_s": w, "cpu_s": c, "wall_ratio": rw, "cpu_ratio": rc}
        print(f"{label:28s} {w * 1e3:8.1f}ms {c * 1e3:8.1f}ms {rw:9.2f} {rc:9.2f}")
    return result


if __name__ == "__main__":
    main()
