"""ProMP references individualized per patient: the passive following mode's model (issue 8).

``model``: ProMPs (eqs. 28-31, 35-37); ``demos``: healthy demonstrations of the raise-arm task;
``individualize``: Algorithm 3 with restarts; ``profile``: patient profiles on disk.
"""
