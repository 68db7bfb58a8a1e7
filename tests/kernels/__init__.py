"""Tests mirroring kernels/ (a package so that their basenames may repeat those of tests/ops and tests/data)."""
