"""fsjax: Hierarchical Fingertip Space precision grasp synthesis (Hang et al., IROS 2014).

The pipeline, one module per stage (the paper's Fig. 1):
``pointcloud`` -> ``fingertip`` -> ``hierarchy`` -> ``hand`` / ``reachability`` -> ``quality``
-> ``search`` -> ``realisation`` -> ``evaluation``.
"""

__version__ = "0.1.0"

from fsjax._batch import on_devices
from fsjax._cache import enable_compilation_cache
from fsjax.pointcloud import OBJECTS
from fsjax.pointcloud import PointCloud
from fsjax.pointcloud import estimate_normals
from fsjax.pointcloud import load_mesh
from fsjax.pointcloud import load_object
from fsjax.pointcloud import subsample
from fsjax.fingertip import FINGERTIP_RADII
from fsjax.fingertip import FingertipSettings
from fsjax.fingertip import FingertipSpace
from fsjax.fingertip import fingertip_space
from fsjax.fingertip import resolve_radius
from fsjax.hierarchy import FingertipHierarchy
from fsjax.hierarchy import PackedHierarchy
from fsjax.hierarchy import build_hierarchy
from fsjax.hierarchy import level_sizes
from fsjax.hand import Hand
from fsjax.hand import barrett
from fsjax.hand import synthetic_hand
from fsjax import hands
from fsjax.reachability import ReachabilityManifold
from fsjax.reachability import ReachabilitySettings
from fsjax.reachability import FieldSettings
from fsjax.reachability import encode
from fsjax.reachability import load_or_build_manifold
from fsjax.reachability import query_exact
from fsjax.reachability import query_fast
from fsjax.reachability import query_grasps
from fsjax.quality import FORCE_CLOSURE_MARGIN
from fsjax.quality import QualitySettings
from fsjax.quality import force_closed
from fsjax.quality import l1_quality
from fsjax.quality import l1_quality_exact
from fsjax.quality import l1_quality_unchecked
from fsjax.scene import ObjectModel
from fsjax.scene import ObjectSettings
from fsjax.scene import SceneSettings
from fsjax.scene import object_model
from fsjax.grasps import REASONS
from fsjax.grasps import GraspBatch
from fsjax.grasps import Reason
from fsjax.realisation import RealisationSettings
from fsjax.realisation import Realiser
from fsjax.realisation import make_collision_check
from fsjax.evaluation import positioning_tolerance
from fsjax.realisation import realise
from fsjax.realisation import realise_batch
from fsjax.dynamic import DynamicScene
from fsjax.dynamic import DynamicSettings
from fsjax.dynamic import dynamic_test
from fsjax.dynamic import replay
from fsjax.search import SearchSettings
from fsjax.search import prepare
from fsjax.evaluation import run_pipeline
from fsjax.evaluation import synthesize_grasps as synthesize

__all__ = [
    "enable_compilation_cache",
    "on_devices",
    "OBJECTS",
    "PointCloud",
    "estimate_normals",
    "load_mesh",
    "load_object",
    "subsample",
    "FINGERTIP_RADII",
    "FingertipSettings",
    "FingertipSpace",
    "fingertip_space",
    "resolve_radius",
    "FingertipHierarchy",
    "PackedHierarchy",
    "build_hierarchy",
    "level_sizes",
    "Hand",
    "barrett",
    "synthetic_hand",
    "hands",
    "ReachabilityManifold",
    "ReachabilitySettings",
    "FieldSettings",
    "encode",
    "load_or_build_manifold",
    "query_exact",
    "query_fast",
    "query_grasps",
    "FORCE_CLOSURE_MARGIN",
    "QualitySettings",
    "force_closed",
    "l1_quality",
    "l1_quality_exact",
    "l1_quality_unchecked",
    "ObjectModel",
    "ObjectSettings",
    "SceneSettings",
    "object_model",
    "REASONS",
    "GraspBatch",
    "Reason",
    "DynamicScene",
    "DynamicSettings",
    "RealisationSettings",
    "Realiser",
    "dynamic_test",
    "make_collision_check",
    "positioning_tolerance",
    "realise",
    "realise_batch",
    "replay",
    "SearchSettings",
    "prepare",
    "run_pipeline",
    "synthesize",
]
