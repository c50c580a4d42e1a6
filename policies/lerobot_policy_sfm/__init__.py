"""LeRobot plugin: the ``sfm`` policy type (Sparse Compositional Flow Matching).

LeRobot imports this distribution by name (``lerobot_policy_*``); importing it registers ``SFMConfig``
under ``--policy.type=sfm``.
"""

from .configuration_sfm import SFMConfig
from .modeling_sfm import SFMPolicy
from .processor_sfm import make_sfm_pre_post_processors

__all__ = ["SFMConfig", "SFMPolicy", "make_sfm_pre_post_processors"]
