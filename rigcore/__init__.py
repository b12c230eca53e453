"""rigcore: the base layer of labrig, below every other package.

Rigid transforms and frames (:mod:`rigcore.geometry`), the camera model (:mod:`rigcore.optics`),
the target model (:mod:`rigcore.target`), resection and robust refinement (:mod:`rigcore.pnp`),
the rasterizer (:mod:`rigcore.render`), evaluation and confidence maths
(:mod:`rigcore.evaluate`, :mod:`rigcore.confidence`), typed configuration
(:mod:`rigcore.config`) and the error hierarchy (:mod:`rigcore.errors`).

It imports numpy, scipy and OpenCV, and nothing else of the project.
"""
