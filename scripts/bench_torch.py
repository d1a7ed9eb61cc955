#!/usr/bin/env python3
"""PointFlowMatch's net in PyTorch: the baseline of the criterion benchmark, and a checkpoint check.

Usage: scripts/bench_torch.py [--profile cpu|paper|smoke] [--batch B] [--threads N]
       scripts/bench_torch.py --serve --settings-json JSON --batch B --threads N
       scripts/bench_torch.py --check CHECKPOINT [--profile P]

Builds PFP's net (PointNetBackbone without T-nets + diffusion_policy's ConditionalUnet1D with
FiLM, the module names of PFP's state dict) in PyTorch from the widths flowdistill resolves for
the profile (`flowdistill plan --json` of a one-expert spec) and times one AdamW step (forward,
weighted MSE, backward, step; median of 10 after 2 warm-ups) on random data.

`--serve` is what `cargo bench --bench pfp` starts: it reads a step count per line on stdin,
runs that many steps of the net the benchmark's settings describe, and answers the seconds,
so that criterion times PyTorch's step in the same run as burn's (README, "Backends and
speed"). Needs torch and numpy: `scripts/libtorch-env` makes `.cache/libtorch` (torch 2.9.0,
the libtorch the `libtorch` backend links).

With `--check CHECKPOINT` it instead loads a flowdistill checkpoint into the PyTorch model
(`strict=False`: BatchNorm's `num_batches_tracked` is absent) and reports the missing and
unexpected keys.
"""
import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class PointNetfeat(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv1 = nn.Conv1d(3, c[0], 1)
        self.conv2 = nn.Conv1d(c[0], c[1], 1)
        self.conv3 = nn.Conv1d(c[1], c[2], 1)
        self.bn1, self.bn2, self.bn3 = nn.BatchNorm1d(c[0]), nn.BatchNorm1d(c[1]), nn.BatchNorm1d(c[2])
        self.out = c[2]

    def forward(self, x):
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        x = self.bn3(self.conv3(x))
        return torch.max(x, 2)[0]


class PointNetBackbone(nn.Module):
    def __init__(self, c, head):
        super().__init__()
        self.backbone = nn.Sequential(
            PointNetfeat(c), nn.Mish(), nn.Linear(c[2], head[0]), nn.Mish(), nn.Linear(head[0], head[1])
        )

    def forward(self, pcd, robot_state):
        b = pcd.shape[0]
        pcd = pcd.reshape(-1, *pcd.shape[2:]).permute(0, 2, 1)
        robot_state = robot_state.reshape(-1, robot_state.shape[-1])
        nx = torch.cat([self.backbone(pcd), robot_state], dim=1)
        return nx.reshape(b, -1)


class Conv1dBlock(nn.Module):
    def __init__(self, i, o, k, g):
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(i, o, k, padding=k // 2), nn.GroupNorm(g, o), nn.Mish())

    def forward(self, x):
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    def __init__(self, i, o, cond_dim, k, g):
        super().__init__()
        self.blocks = nn.ModuleList([Conv1dBlock(i, o, k, g), Conv1dBlock(o, o, k, g)])
        self.out_channels = o
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * o), nn.Unflatten(-1, (-1, 1)))
        self.residual_conv = nn.Conv1d(i, o, 1) if i != o else nn.Identity()

    def forward(self, x, cond):
        out = self.blocks[0](x)
        embed = self.cond_encoder(cond).reshape(cond.shape[0], 2, self.out_channels, 1)
        out = embed[:, 0] * out + embed[:, 1]
        return self.blocks[1](out) + self.residual_conv(x)


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, x):
        half = self.dim // 2
        emb = math.log(10000) / (half - 1)
        emb = torch.exp(torch.arange(half, device=x.device) * -emb)
        emb = x[:, None] * emb[None, :]
        return torch.cat((emb.sin(), emb.cos()), dim=-1)


class ConditionalUnet1D(nn.Module):
    def __init__(self, input_dim, global_cond_dim, dsed, down_dims, k, g):
        super().__init__()
        all_dims = [input_dim] + list(down_dims)
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed)
        )
        cond_dim = dsed + global_cond_dim
        in_out = list(zip(all_dims[:-1], all_dims[1:]))
        mid = all_dims[-1]
        self.mid_modules = nn.ModuleList(
            [ConditionalResidualBlock1D(mid, mid, cond_dim, k, g), ConditionalResidualBlock1D(mid, mid, cond_dim, k, g)]
        )
        self.down_modules = nn.ModuleList()
        for ind, (di, do) in enumerate(in_out):
            last = ind >= len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1D(di, do, cond_dim, k, g),
                        ConditionalResidualBlock1D(do, do, cond_dim, k, g),
                        nn.Conv1d(do, do, 3, 2, 1) if not last else nn.Identity(),
                    ]
                )
            )
        self.up_modules = nn.ModuleList()
        for ind, (di, do) in enumerate(reversed(in_out[1:])):
            last = ind >= len(in_out) - 1
            self.up_modules.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1D(do * 2, di, cond_dim, k, g),
                        ConditionalResidualBlock1D(di, di, cond_dim, k, g),
                        nn.ConvTranspose1d(di, di, 4, 2, 1) if not last else nn.Identity(),
                    ]
                )
            )
        self.final_conv = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], k, g), nn.Conv1d(down_dims[0], input_dim, 1))

    def forward(self, sample, timestep, global_cond):
        x = sample.permute(0, 2, 1)
        glob = torch.cat([self.diffusion_step_encoder(timestep), global_cond], dim=-1)
        h = []
        for resnet, resnet2, down in self.down_modules:
            x = resnet2(resnet(x, glob), glob)
            h.append(x)
            x = down(x)
        for m in self.mid_modules:
            x = m(x, glob)
        for resnet, resnet2, up in self.up_modules:
            x = torch.cat((x, h.pop()), dim=1)
            x = up(resnet2(resnet(x, glob), glob))
        return self.final_conv(x).permute(0, 2, 1)


# diffusion_policy's Downsample1d / Upsample1d wrap the conv in `.conv`: match the names.
class Wrap(nn.Module):
    def __init__(self, conv):
        super().__init__()
        self.conv = conv

    def forward(self, x):
        return self.conv(x)


class PfpPolicy(nn.Module):
    """`obs_encoder` + `diffusion_net`, the attribute names of PFP's FMPolicy."""

    def __init__(self, s):
        super().__init__()
        c1, f = s["pointnet_width"], s["feature_dim"]
        self.obs_encoder = PointNetBackbone([c1, 2 * c1, s["pointnet_out"]], [2 * f, f])
        w = s["unet_width"]
        self.diffusion_net = ConditionalUnet1D(
            10, s["obs_steps"] * (f + 10), s["time_dim"], [w, 2 * w, 4 * w], 5, s["groups"]
        )
        for stage in list(self.diffusion_net.down_modules) + list(self.diffusion_net.up_modules):
            if not isinstance(stage[2], nn.Identity):
                stage[2] = Wrap(stage[2])
        self.s = s


def settings(profile):
    spec = f"name: b\nsuite: panda\nprofile: {profile}\ntasks: [close_door]\nmethods: [expert]\nseeds: [0]\n"
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
        f.write(spec)
    out = subprocess.run([os.path.join(ROOT, "flowdistill"), "plan", f.name, "--json"], capture_output=True, text=True, check=True)
    os.unlink(f.name)
    cells = json.loads(out.stdout)["cells"]
    expert = next(c for c in cells if c["method"] == "expert")
    data = next(c for c in cells if c["method"] == "demos")
    return {**data["settings"], **expert["settings"]}


def make_step(s, batch, threads):
    """The net, its AdamW, one random batch and a function that takes one training step on
    it (forward, PFP's weighted MSE, backward, step)."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = PfpPolicy(s)
    params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.AdamW(model.parameters(), lr=s["lr"], betas=(s["beta1"], s["beta2"]), eps=s["eps"], weight_decay=s["weight_decay"])
    n, steps, horizon = s["cloud_points"], s["obs_steps"], s["horizon"]
    pcd = torch.rand(batch, steps, n, 3)
    state = torch.rand(batch, steps, 10)
    z1 = torch.rand(batch, horizon, 10)

    def step():
        nx = model.obs_encoder(pcd, state)
        t = torch.rand(batch, 1, 1)
        z0 = torch.randn_like(z1)
        zt = t * z1 + (1 - t) * z0
        v = model.diffusion_net(zt, t.reshape(batch) * s["time_scale"], nx)
        target = z1 - z0
        loss = 10 * F.mse_loss(v[..., :3], target[..., :3]) + 10 * F.mse_loss(v[..., 3:9], target[..., 3:9]) + F.mse_loss(v[..., 9], target[..., 9])
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step, params


def torch_step(s, batch, threads, steps=10, warmup=2):
    """Median seconds of `steps` steps after `warmup` untimed ones, and the parameter count."""
    step, params = make_step(s, batch, threads)
    for _ in range(warmup):
        step()
    times = []
    for i in range(steps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2], params


def serve(s, batch, threads, warmup):
    """For the criterion benchmark (harness/benches/pfp.rs): reads a step count per line, runs
    that many AdamW steps of the same net on one random batch, answers the seconds they took;
    0 ends. The first line out says what it is."""
    step, params = make_step(s, batch, threads)
    for _ in range(warmup):
        step()
    print(f"ready: torch {torch.__version__}, {params / 1e6:.2f} M parameters, batch {batch}, {threads} threads", flush=True)
    for line in sys.stdin:
        k = int(line)
        if k == 0:
            break
        t0 = time.perf_counter()
        for _ in range(k):
            step()
        print(time.perf_counter() - t0, flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="cpu", choices=["cpu", "paper", "smoke"])
    ap.add_argument("--batch", type=int)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--check")
    ap.add_argument("--serve", action="store_true")
    ap.add_argument("--settings-json")
    ap.add_argument("--warmup", type=int, default=None, help="untimed steps first (--serve: before ready; default 0, else 2)")
    ap.add_argument("--steps", type=int, default=10, help="timed steps (not --serve)")
    ap.add_argument("--json", action="store_true", help="print one JSON line (not --serve)")
    a = ap.parse_args()
    if a.serve:
        return serve(json.loads(a.settings_json), a.batch, a.threads, a.warmup or 0)
    s = json.loads(a.settings_json) if a.settings_json else settings(a.profile)
    if a.check:
        from pathlib import Path

        raw = Path(a.check).read_bytes()
        n = int.from_bytes(raw[:8], "little")
        header = json.loads(raw[8 : 8 + n])
        import numpy as np

        state = {}
        for k, v in header.items():
            if k == "__metadata__":
                continue
            lo, hi = v["data_offsets"]
            state[k] = torch.from_numpy(np.frombuffer(raw[8 + n + lo : 8 + n + hi], dtype="<f4").reshape(v["shape"]).copy())
        model = PfpPolicy(s)
        r = model.load_state_dict(state, strict=False)
        print(json.dumps({"missing": r.missing_keys, "unexpected": r.unexpected_keys}, indent=1))
        return
    batch = a.batch or (s["batch_size"] if a.profile == "cpu" else 8)
    tt, params = torch_step(s, batch, a.threads, a.steps, 2 if a.warmup is None else a.warmup)
    if a.json:
        print(json.dumps({"torch": torch.__version__, "parameters": params, "batch": batch, "threads": a.threads, "seconds_per_step": tt}))
        return
    print(f"profile {a.profile}: {params / 1e6:.2f} M parameters, batch {batch}, {a.threads} threads")
    print(f"pytorch {torch.__version__}: {tt:.3f} s per training step")


if __name__ == "__main__":
    sys.exit(main())
