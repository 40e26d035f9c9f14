"""Synthetic NOCS-format data: procedural shapes, headless rendering, dataset generation.

- :mod:`glissando.synth.shapes`: parametric families of the six NOCS categories (canonical frame).
- :mod:`glissando.synth.render`: moderngl/EGL and embree renderers behind one interface.
- :mod:`glissando.synth.encode`: the CAMERA per-image encodings and a deterministic PNG writer.
- :mod:`glissando.synth.generate`: scenes, frames, ``generate_dataset`` (``glissando generate``).

Nothing heavy is imported here; see ``docs/synthetic-data.md``.
"""
