"""fsjax: Hierarchical Fingertip Space precision grasp synthesis (Hang et al., IROS 2014).

The pipeline, one module per stage (the paper's Fig. 1):
``pointcloud`` -> ``fingertip`` -> ``hierarchy`` -> ``hand`` / ``reachability`` -> ``quality``
-> ``search`` -> ``realisation`` -> ``evaluation``.
"""

__version__ = "0.1.0"

from fsjax._cache import enable_compilation_cache
from fsjax.hand import Hand
from fsjax.hand import barrett
from fsjax.hand import synthetic_hand

__all__ = [
    "enable_compilation_cache",
    "Hand",
    "barrett",
    "synthetic_hand",
]
