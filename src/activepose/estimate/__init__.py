"""Multi-view estimation: translation, data association, symmetry-aware orientation mixture, scene state.

Paper §3.1–3.3; the DESIGN §5 contract is :func:`estimate_translation` and :class:`OrientationMixture`.
:class:`SceneEstimator` (``scene``) coordinates the stages (``refit``, ``lifecycle``, ``probe``, ``orient``,
``alignment``, ``rescue``, ``registration``: the cameras) over an ``observations``
table; :class:`SceneConfig` (``config``) holds their settings;
a view's measurements on demand come through the :class:`ViewMeasurer` protocol (``measurer``). numpy only.
"""

from .association import AssociationConfig, associate, epipolar_chi2, fundamental_matrix, propose_objects
from .cameras import ViewCorrection, ViewResidual, bundle_adjust, camera_covariance, camera_jacobian
from .collision import MAX_OVERLAP, PartVolume, fit_rank, overlap_matrix, part_volume, suppress_interpenetrating
from .confidence import MAX_FIT_RATIO, MAX_SIGMA_RATIO, MIN_SUPPORT, confident
from .config import (
    DEFAULT_WORKSPACE,
    EXACT_CAMERAS,
    SIMULATED_SCENE,
    CameraConfig,
    OrientationConfig,
    ProbeConfig,
    RefineConfig,
    RescueConfig,
    SceneConfig,
)
from .measurer import EdgeMaps, Measurements, Orientation, Probe, ViewMeasurer
from .mixture import OrientationMixture
from .orientation import Component, MixtureBank, mixture_entropy_upper_bound
from .scene import ObjectEstimate, SceneEstimator, ViewReport
from .simulate import NoiseModel, SimulatedView, simulate_view, simulate_views
from .translation import (
    CHI2_2DOF_99,
    TranslationResult,
    differential_entropy,
    estimate_translation,
    fit_translation,
    triangulate,
)

__all__ = [
    "estimate_translation",
    "fit_translation",
    "TranslationResult",
    "triangulate",
    "differential_entropy",
    "CHI2_2DOF_99",
    "OrientationMixture",
    "Component",
    "MixtureBank",
    "mixture_entropy_upper_bound",
    "AssociationConfig",
    "associate",
    "epipolar_chi2",
    "fundamental_matrix",
    "propose_objects",
    "Measurements",
    "Probe",
    "ViewMeasurer",
    "Orientation",
    "EdgeMaps",
    "SceneConfig",
    "OrientationConfig",
    "RefineConfig",
    "ProbeConfig",
    "RescueConfig",
    "CameraConfig",
    "EXACT_CAMERAS",
    "camera_covariance",
    "camera_jacobian",
    "bundle_adjust",
    "ViewCorrection",
    "ViewResidual",
    "SIMULATED_SCENE",
    "DEFAULT_WORKSPACE",
    "SceneEstimator",
    "ObjectEstimate",
    "ViewReport",
    "confident",
    "MIN_SUPPORT",
    "MAX_FIT_RATIO",
    "MAX_SIGMA_RATIO",
    "MAX_OVERLAP",
    "PartVolume",
    "part_volume",
    "fit_rank",
    "overlap_matrix",
    "suppress_interpenetrating",
    "NoiseModel",
    "SimulatedView",
    "simulate_view",
    "simulate_views",
]
