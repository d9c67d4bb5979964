"""Names of the built-in scenes, torch-free: validating a job, dataset or bench file checks a
``builtin:cornell_box:<variant>`` name without importing the scene package (which imports torch)."""

#: Variants with Mitsuba references in tests/data (Bitterli's single light).
CORNELL_VARIANTS = ("diffuse", "glossy", "plastic")
#: Every variant ``scene.builtin.cornell_box`` builds (``chromatic``: three coloured lights).
ALL_CORNELL_VARIANTS = CORNELL_VARIANTS + ("chromatic",)
