"""Tiny fake copies of raw datasets, in their native layouts, generated from the analytic scene.

Each ``converters/fakes/<dataset>.py`` has ``write(root, **size) -> Truth``. The converter tests,
the README demo and the benchmarks use them, so all three exercise the same native-layout code.
"""
