"""Test tooling shipped with the package, shared by ``tests/`` and ``scripts/`` (no test module imports
another; tests/test_imports.py checks it):

* :mod:`.scenegen`: random scenes; :mod:`.scenes`: small fixed scenes (XML writers, lights, a sky).
* :mod:`.stats`: the statistics that compare estimators with references; :mod:`.power`: their power.
* :mod:`.cache`: converged references and other renders computed once per test run.
* :mod:`.sequences`: the last frames of independent sequences of a reuse method.
* :mod:`.restir_pt_runs`: the ReSTIR PT harness (Cornell box, settings, replica bands, block z test).
* :mod:`.mitsuba_ref`: side-by-side Mitsuba 3 queries and Mitsuba reference images;
  :mod:`.bsdf_checks`: one BSDF against its math and Mitsuba; :mod:`.shift_checks`: shift identities.
* :mod:`.checkout`: the repository's test data and shared scenes (skips where missing).
* :mod:`.stages`: fresh compiled stages for a test (a backend, the traced and lane-split one).

Only :mod:`.scenegen` is imported here; the other modules are imported by name."""
from .scenegen import BSDFS, LIGHTINGS, TRANSMISSIVE, RandomScene, generate_scene, lighting_flags, plugin_xml, random_bsdf

__all__ = ["BSDFS", "LIGHTINGS", "TRANSMISSIVE", "RandomScene", "generate_scene", "lighting_flags", "plugin_xml",
           "random_bsdf"]
