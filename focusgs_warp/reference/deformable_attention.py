"""Slow, independent twin of ``focusgs_warp.model.deformable_attention`` (tests and debugging only).

Explicit Python loops over queries, views, levels and key points; own quaternion maths, pinhole
projection, bilinear lookup (zeros outside, pixel centres at +0.5, i.e. grid_sample with
align_corners=False) and masked softmax. Torch ops on small tensors only, so autograd works through it.
It never calls the model code: the learned parameters are passed in as a dict (see
:func:`deformable_attention_reference`).
"""

from __future__ import annotations

import math

import torch


def _rotmat(q: torch.Tensor) -> torch.Tensor:
    """R = I + 2 w [v]x + 2 [v]x^2 for a unit quaternion (w, v)."""
    q = q / torch.sqrt((q * q).sum())
    w, v = q[0], q[1:]
    zero = torch.zeros((), dtype=q.dtype)
    vx = torch.stack([
        torch.stack([zero, -v[2], v[1]]),
        torch.stack([v[2], zero, -v[0]]),
        torch.stack([-v[1], v[0], zero]),
    ])
    return torch.eye(3, dtype=q.dtype) + 2 * w * vx + 2 * vx @ vx


def _mlp_camera(desc: torch.Tensor, layers) -> torch.Tensor:
    """(Linear -> ReLU -> LayerNorm) per entry of ``layers`` = [(W, b, gamma, beta), ...]."""
    x = desc
    for W, b, gamma, beta in layers:
        x = torch.clamp(W @ x + b, min=0)
        mu = x.mean()
        var = ((x - mu) ** 2).mean()
        x = (x - mu) / torch.sqrt(var + 1e-5) * gamma + beta
    return x


def _bilinear(fmap: torch.Tensor, un: torch.Tensor, vn: torch.Tensor) -> torch.Tensor:
    """Value [C] of fmap [C, h, w] at unit coordinates (un, vn); zero outside."""
    C, h, w = fmap.shape
    px, py = un * w - 0.5, vn * h - 0.5
    x0, y0 = math.floor(float(px.detach())), math.floor(float(py.detach()))
    ax, ay = px - x0, py - y0
    out = torch.zeros(C, dtype=fmap.dtype)
    for dx, wx in ((0, 1 - ax), (1, ax)):
        for dy, wy in ((0, 1 - ay), (1, ay)):
            x, y = x0 + dx, y0 + dy
            if 0 <= x < w and 0 <= y < h:
                out = out + wx * wy * fmap[:, y, x]
    return out


def _key_points(feat, mean, scale, quat, params, cfg) -> list[torch.Tensor]:
    fs = cfg["fix_scale"]
    local = [torch.zeros(3, dtype=mean.dtype)]
    for axis in range(3):
        for sign in (1.0, -1.0):
            e = torch.zeros(3, dtype=mean.dtype)
            e[axis] = sign * fs
            local.append(e)
    if cfg["num_learnable"] > 0:
        raw = params["learnable_w"] @ feat + params["learnable_b"]
        learned = 1.0 / (1.0 + torch.exp(-raw)) - 0.5
        for k in range(cfg["num_learnable"]):
            local.append(learned[3 * k:3 * k + 3] * cfg["learnable_scale"])
    R = _rotmat(quat)
    return [mean + R @ (off * scale) for off in local]


def deformable_attention_reference(
    features, means, scales, quats_wxyz, feature_maps, Ks, viewmats, *, image_size, params, cfg, pos_embed=None
):
    """Brute-force multi-view deformable attention, [Q, C] ("add") or [Q, 2C] ("cat").

    Args:
        features [Q, C], means [Q, 3], scales [Q, 3], quats_wxyz [Q, 4], feature_maps: L x [V, C, h, w],
        Ks [V, 3, 3], viewmats [V, 4, 4], image_size (H, W) pixels, pos_embed [Q, C] or None.
        params: ``learnable_w`` [3*NL, C], ``learnable_b``; ``weights_w`` [G*L*P (*V), C], ``weights_b``;
            ``camera`` list of (W, b, gamma, beta) or None; ``out_w`` [C, C], ``out_b``.
        cfg: dict with fix_scale, num_learnable, learnable_scale, num_groups, depth_eps, residual,
            use_camera_embed.
    """
    H, W = image_size
    Q, C = features.shape
    V, L, G = Ks.shape[0], len(feature_maps), cfg["num_groups"]
    P = 7 + cfg["num_learnable"]
    Cg = C // G
    outputs = []
    for q in range(Q):
        feat = features[q]
        x = feat if pos_embed is None else feat + pos_embed[q]
        pts = _key_points(feat, means[q], scales[q], quats_wxyz[q], params, cfg)
        logits, values, valid = {}, {}, {}
        for v in range(V):
            if cfg["use_camera_embed"]:
                K, M = Ks[v], viewmats[v]
                intr = torch.stack([K[0, 0] / W, K[1, 1] / H, K[0, 2] / W, K[1, 2] / H])
                desc = torch.cat([M[:3, :4].reshape(12), intr])
                lv = params["weights_w"] @ (x + _mlp_camera(desc, params["camera"])) + params["weights_b"]
            else:
                n = L * P * G
                lv = (params["weights_w"] @ x + params["weights_b"])[v * n:(v + 1) * n]
            lv = lv.reshape(L, P, G)
            for p in range(P):
                cam = viewmats[v, :3, :3] @ pts[p] + viewmats[v, :3, 3]
                z = cam[2]
                ok = bool(z > cfg["depth_eps"])
                un = vn = None
                if ok:
                    un = (Ks[v, 0, 0] * cam[0] / z + Ks[v, 0, 2]) / W
                    vn = (Ks[v, 1, 1] * cam[1] / z + Ks[v, 1, 2]) / H
                    ok = 0 < float(un.detach()) < 1 and 0 < float(vn.detach()) < 1
                for lvl in range(L):
                    valid[v, lvl, p] = ok
                    logits[v, lvl, p] = lv[lvl, p]
                    if ok:
                        values[v, lvl, p] = _bilinear(feature_maps[lvl][v], un, vn)
        agg = torch.zeros(C, dtype=features.dtype)
        for g in range(G):
            keys = [k for k in logits if valid[k]]
            if not keys:
                continue
            m = torch.stack([logits[k][g] for k in keys]).max()
            e = [torch.exp(logits[k][g] - m) for k in keys]
            total = sum(e)
            for k, ek in zip(keys, e):
                sel = torch.zeros(C, dtype=features.dtype)
                sel[g * Cg:(g + 1) * Cg] = 1.0
                agg = agg + (ek / total) * values[k] * sel
        out = params["out_w"] @ agg + params["out_b"]
        outputs.append(out + feat if cfg["residual"] == "add" else torch.cat([out, feat]))
    return torch.stack(outputs)
