"""xspine_model: ACT policies trained on xspine_data stores (training, rollout and grading arrive with later issues).

Import direction: xspine_model imports xspine_data, never the reverse.
"""

__version__ = "0.1.0"
