"""The scene context every integrator reads, built once per Renderer on its device."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Optional

import torch

from ..accel import EmbreeIntersector
from ..materials import MaterialTable
from ..sampling import EmitterSampler
from ..sampling.environment import Environment
from ..scene.features import Pipeline
from .compiled import Stages
from ..tracing.surface import SceneGeometry

if TYPE_CHECKING:   # annotations only (these modules import torch-heavy code or sit above this one)
    from ..media import MediaContext
    from ..sampling.delta_lights import DeltaLights
    from ..scene.features import SceneFeatures

__all__ = ["RenderContext"]


@dataclass
class RenderContext:
    """Everything the integrators need about a scene, built once per Renderer on its device.

    With animated shapes the Renderer also keeps *last* frame's context (its geometry and BVH) and
    hands it to the integrators explicitly (``FrameInputs.prev_ctx``); a context never points to
    another one.
    """

    geometry: SceneGeometry
    materials: MaterialTable
    emitters: EmitterSampler
    intersector: EmbreeIntersector
    env_radiance: torch.Tensor | None
    device: torch.device
    timings: dict[str, float] = field(default_factory=dict)
    features: Optional["SceneFeatures"] = None                      # what the scene contains and needs
    pipeline: Pipeline = field(default_factory=Pipeline.generic)    # stages that run (all: generic)
    environment: Optional[Environment] = None    # None: no environment (a constant one is built from env_radiance)
    delta_lights: Optional["DeltaLights"] = None  # point / spot / directional lights on the device, or None
    stages: Stages = field(default_factory=Stages.eager)   # bounce stages, eager or compiled (RenderConfig.compile)
    media: Optional["MediaContext"] = None        # participating media of the scene, else None

    def __post_init__(self):
        if self.environment is None and self.env_radiance is not None:
            self.environment = Environment.constant(self.env_radiance, self.device)

    def timed(self, stage: str, t0: float) -> None:
        """Add the seconds since ``t0`` (``time.perf_counter``) to stage ``stage``."""
        self.timings[stage] = self.timings.get(stage, 0.0) + (time.perf_counter() - t0)

    def snapshot(self) -> "RenderContext":
        """A context holding this one's current geometry, materials, emitters and BVH (the previous
        frame's scene, kept when animated shapes move)."""
        return RenderContext(geometry=self.geometry, materials=self.materials, emitters=self.emitters,
                             intersector=self.intersector, env_radiance=self.env_radiance, device=self.device,
                             environment=self.environment, delta_lights=self.delta_lights, stages=self.stages,
                             media=self.media)
