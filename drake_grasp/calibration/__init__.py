"""Calibration experiments: recognition (Fig. 3), cluster score and grasp quality (Fig. 5). Run-time code reads only the fitted curves (drake_grasp.curves)."""
