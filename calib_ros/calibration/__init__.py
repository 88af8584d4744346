"""Camera calibration: detection, closed-form initial values, bundle adjustment, gate."""
