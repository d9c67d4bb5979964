"""Test tooling shipped with the package: random scenes (:mod:`.scenegen`) and the statistics that
compare estimators with references (:mod:`.stats`), shared by ``tests/`` and ``scripts/accuracy_sweep.py``."""
from .scenegen import BSDFS, TRANSMISSIVE, RandomScene, generate_scene, plugin_xml, random_bsdf

__all__ = ["BSDFS", "TRANSMISSIVE", "RandomScene", "generate_scene", "plugin_xml", "random_bsdf"]
