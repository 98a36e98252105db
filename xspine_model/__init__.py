"""xspine_model: policies trained on xspine_data stores, rolled out in the simulator or on real X-rays, and graded.

One folder per concern; imports run down this list, never up (``tests/test_architecture.py``):

- ``cli`` : ``xspine-model`` (parses, calls, prints).
- ``xray/`` : run-xray, a policy on static calibrated X-rays (images, views, the run); foreign-physics DRRs.
- ``dagger/`` : DAgger: the ``corrections`` plugin stage (the expert's labels of a policy's states) and the rounds.
- ``evaluation/`` : closed-loop rollouts and the reference policies, grading, eval tables, diagnose, report.
- ``training/`` : the training loop and checkpoints (safetensors, never pickles).
- ``config`` : run configs (TOML): ``[model]`` (the kind's ``Config``), ``[train]``, ``[augment]``.
- ``policies/`` : the policy interface and ``KINDS`` registry, temporal ensembling, and one folder per kind
  (``act/``, ``landmarks/``).
- ``datasets/`` : training samples from episode stores (windows, statistics) and image augmentation.

Import direction across packages: xspine_model imports xspine_data, never the reverse.
"""

__version__ = "0.1.0"
