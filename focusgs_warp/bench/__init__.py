"""Benchmarks behind ``focusgs bench NAME``: each module defines ``add_arguments`` and ``run``."""
