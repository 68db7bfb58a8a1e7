"""scripts/sky_error.py: the degree-2 SH fit and the pooled PSNR, against direct computation."""

import math

import torch


def test_sh2_fit_is_exact_for_a_degree_2_sky_and_not_for_a_sharper_one(load_script):
    mod = load_script("sky_error")
    g = torch.Generator().manual_seed(0)
    dirs = torch.nn.functional.normalize(torch.randn(500, 3, generator=g), dim=-1)
    x, y, z = dirs.unbind(-1)
    smooth = torch.stack([0.5 + 0.2 * z, 0.4 + 0.1 * x * y, 0.3 + 0.2 * z * z - 0.1 * x], -1)  # in SH degree <= 2
    assert float(mod._sh2_fit(dirs, smooth)) < 1e-10
    sharp = torch.stack([(z > 0.3).float()] * 3, -1)  # a step: no quadratic matches it
    assert float(mod._sh2_fit(dirs, sharp)) > 1e-3


def test_psnr_pools_the_mean_squared_errors(load_script):
    mod = load_script("sky_error")
    assert mod._psnr([]) is None
    got = mod._psnr([torch.tensor(0.01), torch.tensor(0.03)])
    assert math.isclose(got, -10 * math.log10(0.02), rel_tol=1e-6)
