"""HOPG: 2D Gaussian fields with decomposed appearance.

Modules: ``render`` (surfel renderer), ``sh`` (real SH + rotation), ``ide`` (Ref-NeRF IDE),
``appearance`` (decomposed albedo/transfer/light/specular and the 3DGS SH baseline),
``rigid`` (rotations, se(3)), ``fields`` (object and background fields), ``scene``
(rendering a rigid frame), ``losses``, ``optim``, ``fit`` (``SceneFit``, ``fit_scene``), ``hands`` (hand field),
``evaluate`` (pose/PSNR figures), ``ply`` (Gaussian PLY export/import), ``sun`` (a key light with
ray-cast shadows).
"""
