"""mocapd.fitting: keypoint model runtime, lifting, body models, KAMA, refinement, filters, A-NeRF."""

from __future__ import annotations


def load_body_model(name_or_path="open"):
    """Load a body model: ``"open"`` (shipped, built from Anny assets) or a path
    to a body-model npz or a user's SMPL .npz/.pkl. See mocapd.fitting.body_model."""
    from mocapd.fitting.body_model import load_body_model as _load

    return _load(name_or_path)
