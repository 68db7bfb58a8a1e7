"""How far a model's bf16 renders are from its fp32 ones (issue 13's bar: >= 40 dB PSNR on a trained checkpoint).

The completion's N_q anchors are a random draw from the 2D mask. With ``ambiguity.query_draw: cdf`` that draw is
discontinuous in the mask: one pixel more or less in it (bf16 depth moving a gradient across ``tau_g``) shifts the
segment index of many draws, and neighbouring segments in (view, row, column) order often lie on opposite sides of
a depth edge, so a bf16 reconstruction that samples its own anchors differs from the fp32 one by a different draw
as much as by precision. The ``race`` draw (the default) moves only the changed pixels' queries. Either way
:func:`bf16_agreement` reports, per target view:

- ``same_anchors``: bf16 with the fp32 reconstruction's anchors (``FocusGS.forward(anchors=...)``): the precision
  alone, which is what the 40 dB bar is about;
- ``own_draw``: bf16 as ``focusgs eval --precision bf16`` runs it, anchors drawn from its own mask;
- ``fp32_other_draw``: fp32 with another seed of the anchor draw: the spread of the draw itself, the scale that
  ``own_draw`` is to be read against.

Models without completion have no draw: only ``own_draw`` is reported.
"""

from __future__ import annotations

import zlib

import torch

from focusgs_warp.eval.metrics import psnr
from focusgs_warp.precision import autocast


def _rgb(recon, sample) -> torch.Tensor:
    return recon.render(sample.targets).rgb.float().clamp(0, 1)


@torch.no_grad()
def bf16_agreement(model, sample) -> dict[str, list[float]]:
    """Per-target-view PSNR [dB] of bf16 (and of a second fp32 draw) against fp32, for one ``sample``.

    ``model`` in eval mode, on ``sample``'s device. Returns ``{"same_anchors", "own_draw", "fp32_other_draw"}``
    (the module docstring), each a list over the target views; only ``own_draw`` without completion.
    """
    if model.training:
        raise ValueError("model: expected eval mode (model.eval()), got training mode")
    device = sample.targets.images.device
    ref = model(sample)
    gold = _rgb(ref, sample)
    with autocast(device, "bf16"):
        out = {"own_draw": psnr(_rgb(model(sample), sample), gold).tolist()}
        anchors = ref.query_anchors()
        if anchors is not None:
            out["same_anchors"] = psnr(_rgb(model(sample, anchors=anchors), sample), gold).tolist()
    if anchors is not None:
        other = torch.Generator().manual_seed(zlib.crc32(sample.key.encode()) + 1)  # not eval mode's seed
        out["fp32_other_draw"] = psnr(_rgb(model(sample, generator=other), sample), gold).tolist()
    return out


def bf16_agreement_bins(model, data, device, bins: int) -> dict:
    """:func:`bf16_agreement` of the first ``bins`` samples of ``data`` (a dataset), moved to ``device``:
    ``{name: [per bin [per view]]}`` plus ``"min"``, each name's lowest view over all bins."""
    rows = [bf16_agreement(model, data[i].to(device)) for i in range(min(bins, len(data)))]
    out = {name: [r[name] for r in rows] for name in rows[0]}
    out["min"] = {name: min(min(v) for v in per_bin) for name, per_bin in out.items()}
    return out


__all__ = ["bf16_agreement", "bf16_agreement_bins"]
