"""Studies: experiments built on the library (DESIGN.md §1, the floor below `cli`).

- `simulation`: seeded simulated IMU + VO runs on the analytic trajectory of a synthetic grid
  sequence (`simulate_runs`, relative or chained absolute VO poses).
- `montecarlo`: ESKF drift and consistency over thousands of those runs in one `vmap`,
  sharded over devices (`study`, `msjax montecarlo`); re-exports `simulation`'s public names.
- `faults`, `fault_model`: the fault study (IMU spikes and NaNs, dropped, duplicated and
  outlier VO frames, blackouts) and its per-class statistics (`msjax montecarlo --faults`).
- `euroc_bias`, `kitti_gps`, `real_data`: the ESKF on real data (`benchmarks/real_data.py`):
  EuRoC V1_02 gyro-bias estimation and INS drift, KITTI 00 IMU + GPS scored by the folder
  README's protocol, and the timeline, input and pose helpers they share.
- `ransac`: the seeded PnP-RANSAC accuracy study (`msjax ransac`).
- `report`: the run report of `msjax run` (table, `summary.json`, TUM files and plots).
"""

from msjax.studies import (
    euroc_bias,
    fault_model,
    faults,
    kitti_gps,
    montecarlo,
    real_data,
    simulation,
)

__all__ = [
    "euroc_bias",
    "fault_model",
    "faults",
    "kitti_gps",
    "montecarlo",
    "real_data",
    "simulation",
]
