"""``focusgs bench model`` writes the min and max of its end-to-end timers beside their medians (CPU, tiny)."""

import json

from focusgs_warp.cli import main


def test_end_to_end_timers_carry_their_min_and_max(tmp_path):
    out = tmp_path / "model.json"
    assert main(["bench", "model", "--device", "cpu", "--scale", "tiny", "--resolution", "32x48", "--rows",
                 "focusgs", "--repeats", "3", "--warmup", "0", "--out", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    for name in ("reconstruction", "render_18", "total"):
        low, mid, high = row[f"{name}_min_ms"], row[f"{name}_ms"], row[f"{name}_max_ms"]
        assert 0 < low <= mid <= high, (name, low, mid, high)
    # three repeats of a whole reconstruction never take the same time to the nanosecond
    assert row["total_min_ms"] < row["total_max_ms"]
