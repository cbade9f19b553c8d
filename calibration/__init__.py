"""mocapd.calibration: camera models, intrinsics/extrinsics estimation, calibration files, triangulation."""
