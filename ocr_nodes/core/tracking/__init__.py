"""From tracked 3D joints to arm angles: frame gate, body frame, IK, smoothing, ingest."""
