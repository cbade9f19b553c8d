"""A-NeRF offline pose refinement (PyTorch; the ``refine`` extra).

Importing this package does not import torch; the submodules do:

- :mod:`.fk` — differentiable forward kinematics of the SMPL skeleton, 6D rotations.
- :mod:`.encoding` — the skeleton-relative encoding (distance + PE with cutoff,
  direction in each joint's frame, ray direction in each joint's frame).
- :mod:`.network` — the NeRF MLPs (the paper's 8×256 with skip, and smaller ones).
- :mod:`.render` — cylinder bounds, coarse/fine sampling, volume rendering (Eq. 3).
- :mod:`.losses` — L1 photometric, pose regulariser, acceleration prior.
- :mod:`.scene` — the input of a job (frames, masks, cameras, background, poses).
- :mod:`.trainer` — the joint optimisation with checkpoints, renders and report.
- :mod:`.job` — a whole refinement job: recording in, refined files out.
"""

from __future__ import annotations


def free_space(folder) -> str:
    """"N MB free" on the file system of folder (what a job's failed write tells the user)."""
    import shutil

    try:
        return f"{shutil.disk_usage(folder).free / 1e6:.1f} MB free"
    except OSError:
        return "free space unknown"
