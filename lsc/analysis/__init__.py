"""Analyses of a compiled OUT_DIR (they read artifacts through the backend interface and
the simulator API; nothing below imports them).

- ``criticality``: C = O × S per functional block, per DPU layer and global, from the
  binary's storage map, its cycle model and a recorded measurement of the CPU side
  (``footprint``), with the cumulative mitigation table (``mitigations``); docs/criticality.md.
"""
