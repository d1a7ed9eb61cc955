#!/usr/bin/env python3
"""NumPy reference forward of PointFlowMatch's policy net, read from a flowdistill checkpoint.

Usage: pfp_reference.py CHECKPOINT.safetensors CONFIG.json INPUTS.bin OUTPUT.bin

The checkpoint carries PFP's PyTorch names and layouts (`obs_encoder.backbone.0.conv1.weight`,
`diffusion_net.down_modules.0.0.blocks.0.block.0.weight`, Linear weights `[out, in]`), so this
file is also the documentation of the mapping: it follows `pfp/backbones/pointnet.py`
(PointNetBackbone without T-nets) and diffusion_policy's `ConditionalUnet1D` line by line,
with BatchNorm in eval mode. CONFIG gives the shapes (points, obs_steps, proprio_dim, horizon,
action_dim, time_dim, time_scale, groups, kernel, batch); INPUTS holds float32 `obs`
[B, S (3N + P)], `z` [B, T A] and `t` [B], in that order; OUTPUT gets the velocity [B, T A]
as float32. Only NumPy is needed (the safetensors header is parsed by hand).
"""
import json
import struct
import sys

import numpy as np


def load_safetensors(path):
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    body = data[8 + n :]
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        assert info["dtype"] == "F32", (name, info["dtype"])
        a, b = info["data_offsets"]
        out[name] = np.frombuffer(body[a:b], dtype="<f4").reshape(info["shape"]).astype(np.float64)
    return out


def mish(x):
    return x * np.tanh(np.log1p(np.exp(-np.abs(x))) + np.maximum(x, 0.0))


def linear(w, prefix, x):
    return x @ w[prefix + ".weight"].T + w[prefix + ".bias"]


def conv1d(w, prefix, x, stride=1, pad=None):
    """x [B, C, L]; weight [O, C, K]; PyTorch's Conv1d (cross-correlation)."""
    weight, bias = w[prefix + ".weight"], w[prefix + ".bias"]
    k = weight.shape[2]
    pad = k // 2 if pad is None else pad
    xp = np.pad(x, ((0, 0), (0, 0), (pad, pad)))
    length = (xp.shape[2] - k) // stride + 1
    out = np.zeros((x.shape[0], weight.shape[0], length))
    for j in range(k):
        taps = xp[:, :, j : j + stride * (length - 1) + 1 : stride]  # [B, C, L]
        out += np.einsum("oc,bcl->bol", weight[:, :, j], taps)
    return out + bias[None, :, None]


def conv_transpose1d(w, prefix, x):
    """PyTorch's ConvTranspose1d(dim, dim, 4, stride 2, padding 1); weight [C_in, C_out, K]."""
    weight, bias = w[prefix + ".weight"], w[prefix + ".bias"]
    b, _, length = x.shape
    k, stride, pad = weight.shape[2], 2, 1
    full = np.zeros((b, weight.shape[1], (length - 1) * stride + k))
    for i in range(length):
        full[:, :, i * stride : i * stride + k] += np.einsum("bc,cok->bok", x[:, :, i], weight)
    out = full[:, :, pad : pad + (length - 1) * stride - 2 * pad + k]
    return out + bias[None, :, None]


def group_norm(w, prefix, x, groups, eps=1e-5):
    b, c, length = x.shape
    g = x.reshape(b, groups, c // groups * length)
    mean = g.mean(axis=2, keepdims=True)
    var = g.var(axis=2, keepdims=True)
    g = (g - mean) / np.sqrt(var + eps)
    x = g.reshape(b, c, length)
    return x * w[prefix + ".weight"][None, :, None] + w[prefix + ".bias"][None, :, None]


def batch_norm(w, prefix, x, eps=1e-5):
    mean, var = w[prefix + ".running_mean"], w[prefix + ".running_var"]
    x = (x - mean[None, :, None]) / np.sqrt(var[None, :, None] + eps)
    return x * w[prefix + ".weight"][None, :, None] + w[prefix + ".bias"][None, :, None]


def pointnet(w, clouds):
    """clouds [M, N, 3] -> [M, F] (PointNetBackbone: PointNetfeat, Mish, Linear, Mish, Linear)."""
    p = "obs_encoder.backbone.0."
    x = clouds.transpose(0, 2, 1)
    x = np.maximum(batch_norm(w, p + "bn1", conv1d(w, p + "conv1", x, pad=0)), 0.0)
    x = np.maximum(batch_norm(w, p + "bn2", conv1d(w, p + "conv2", x, pad=0)), 0.0)
    x = batch_norm(w, p + "bn3", conv1d(w, p + "conv3", x, pad=0))
    x = x.max(axis=2)
    x = linear(w, "obs_encoder.backbone.2", mish(x))
    return linear(w, "obs_encoder.backbone.4", mish(x))


def conv_block(w, prefix, x, groups):
    return mish(group_norm(w, prefix + ".block.1", conv1d(w, prefix + ".block.0", x), groups))


def res_block(w, prefix, x, cond, groups):
    out = conv_block(w, prefix + ".blocks.0", x, groups)
    embed = linear(w, prefix + ".cond_encoder.1", mish(cond))  # [B, 2 C]
    c = out.shape[1]
    scale, bias = embed[:, :c, None], embed[:, c:, None]
    out = conv_block(w, prefix + ".blocks.1", scale * out + bias, groups)
    if prefix + ".residual_conv.weight" in w:
        x = conv1d(w, prefix + ".residual_conv", x, pad=0)
    return out + x


def sinusoidal(t, dim):
    half = dim // 2
    freqs = np.exp(-np.log(10000.0) * np.arange(half) / (half - 1))
    arg = t[:, None] * freqs[None, :]
    return np.concatenate([np.sin(arg), np.cos(arg)], axis=1)


def unet(w, x, t, cond, cfg):
    """x [B, A, T], t [B] (already scaled), cond [B, C] -> [B, A, T]."""
    d = "diffusion_net."
    g = cfg["groups"]
    temb = sinusoidal(t, cfg["time_dim"])
    temb = linear(w, d + "diffusion_step_encoder.3", mish(linear(w, d + "diffusion_step_encoder.1", temb)))
    glob = np.concatenate([temb, cond], axis=1)
    n_down = len({k.split(".")[2] for k in w if k.startswith(d + "down_modules.")})
    n_up = len({k.split(".")[2] for k in w if k.startswith(d + "up_modules.")})
    h = []
    for i in range(n_down):
        p = f"{d}down_modules.{i}"
        x = res_block(w, p + ".0", x, glob, g)
        x = res_block(w, p + ".1", x, glob, g)
        h.append(x)
        if p + ".2.conv.weight" in w:
            x = conv1d(w, p + ".2.conv", x, stride=2, pad=1)
    for i in range(2):
        x = res_block(w, f"{d}mid_modules.{i}", x, glob, g)
    for i in range(n_up):
        p = f"{d}up_modules.{i}"
        x = np.concatenate([x, h.pop()], axis=1)
        x = res_block(w, p + ".0", x, glob, g)
        x = res_block(w, p + ".1", x, glob, g)
        if p + ".2.conv.weight" in w:
            x = conv_transpose1d(w, p + ".2.conv", x)
    x = conv_block(w, d + "final_conv.0", x, g)
    return conv1d(w, d + "final_conv.1", x, pad=0)


def main():
    ckpt, config, inputs, output = sys.argv[1:5]
    w = load_safetensors(ckpt)
    with open(config) as f:
        cfg = json.load(f)
    b, n, s, p = cfg["batch"], cfg["points"], cfg["obs_steps"], cfg["proprio_dim"]
    horizon, a = cfg["horizon"], cfg["action_dim"]
    raw = np.fromfile(inputs, dtype="<f4").astype(np.float64)
    o = s * (3 * n + p)
    obs = raw[: b * o].reshape(b, s, 3 * n + p)
    z = raw[b * o : b * o + b * horizon * a].reshape(b, horizon, a)
    t = raw[b * o + b * horizon * a :]
    clouds = obs[:, :, : 3 * n].reshape(b * s, n, 3)
    feats = pointnet(w, clouds)  # [B S, F]
    cond = np.concatenate([feats, obs[:, :, 3 * n :].reshape(b * s, p)], axis=1).reshape(b, -1)
    v = unet(w, z.transpose(0, 2, 1), t * cfg["time_scale"], cond, cfg)
    v.transpose(0, 2, 1).reshape(b, horizon * a).astype("<f4").tofile(output)


if __name__ == "__main__":
    main()
