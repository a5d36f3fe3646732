"""The anomaly detector (paper: "Anomaly Detector", eqs. (24)-(27), Algorithm 2) and its VAE baseline.

``windows``: the 21-channel sliding window and its normalisation; ``diffusion``: the DDPM scorer;
``vae``: the Zhang et al. (2023) style baseline; ``live``: the detector beside the control task;
``data``: the healthy training sessions. See docs/detector.md.
"""
