"""Ahead-of-time compilation for hardware this host does not have.

topology.py  TPU slices as libtpu compile-only devices, and the chips' peaks
hlo.py       FLOPs, collectives and buffers read from optimized HLO text
report.py    `nbs compile`: the config's steps compiled, with the per-chip report
"""
