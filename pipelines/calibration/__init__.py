"""Calibration: pivot (tool tip), hand-eye (AX=XB, AX=ZB) and transform-chain sensitivity.
Each result carries its uncertainty."""
