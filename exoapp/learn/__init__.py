"""Shared training machinery for exoapp's learned models (the intention predictor, the anomaly detector).

- :mod:`exoapp.learn.distributed`: torchrun / torch.distributed set-up (gloo on CPU, nccl on CUDA);
- :mod:`exoapp.learn.trainer`: one ``fit`` loop (AdamW, DistributedSampler, progress bar on rank 0);
- :mod:`exoapp.learn.weights`: safetensors weights with the architecture in their metadata and a
  model card beside them; never pickle.

Importing this package imports torch; keep it out of ``exoapp --help``'s import path.
"""
