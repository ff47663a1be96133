"""ISO 9283 / GB/T 12642 performance testing: the characteristics (pure functions on arrays), the recordings of
a set and their reader, the result tables, the test program (cube, cycles, paths) and the virtual cell's test.

- :mod:`calib.iso.characteristics`: pose, distance, path accuracy and repeatability, stabilization, overshoot;
- :mod:`calib.iso.recordings`: ``SET/iso/`` read, validated, converted to SI and to the base frame;
- :mod:`calib.iso.tables`: a set's results (``iso.json``), laid out like the paper's Tables 2-7;
- :mod:`calib.iso.program`: the test cube, its poses and paths, with joint solutions;
- :mod:`calib.iso.virtual`: the virtual cell's recordings of the test.
"""
