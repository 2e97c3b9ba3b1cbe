"""The core both halves share: errors, rigid transforms, the camera model, config validation,
atomic file writes and CLI plumbing. Nothing here imports the device's or the workstation's layers."""
