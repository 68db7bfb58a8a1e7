"""scripts/launch_profile.py counts with the package's roofline (focusgs_warp.bench.roofline, tested there)."""

from focusgs_warp.bench import roofline


def test_the_script_uses_the_package_counter(load_script):
    script = load_script("launch_profile")
    assert script.Counter is roofline.Counter and script.CARDS is roofline.CARDS
    assert script.counting is roofline.counting and script.summary is roofline.summary
