"""Studies: experiments built on the library (DESIGN.md §1, the floor below `cli`).

- `montecarlo`: ESKF drift and consistency over thousands of simulated runs in one `vmap`,
  sharded over devices (`msjax montecarlo`).
- `faults`, `fault_model`: the fault study (IMU spikes and NaNs, dropped, duplicated and
  outlier VO frames, blackouts) and its per-class statistics (`msjax montecarlo --faults`).
"""

from msjax.studies import fault_model, faults, montecarlo

__all__ = ["fault_model", "faults", "montecarlo"]
