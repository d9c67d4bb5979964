"""Test tooling shipped with the package: random scenes (:mod:`.scenegen`) and the statistics that
compare estimators with references (:mod:`.stats`), shared by ``tests/`` and ``scripts/accuracy_sweep.py``."""
from .scenegen import BSDFS, LIGHTINGS, TRANSMISSIVE, RandomScene, generate_scene, lighting_flags, plugin_xml, random_bsdf

__all__ = ["BSDFS", "LIGHTINGS", "TRANSMISSIVE", "RandomScene", "generate_scene", "lighting_flags", "plugin_xml",
           "random_bsdf"]
