"""polyhop.perception: overhead camera → calibrated convex obstacle polygons (docs/perception.md).

Modules: ``camera``/``cameras`` (frame sources), ``markers``/``calibration`` (pixel → floor),
``segmenter`` + ``opencv_segmenter``/``promptable``/``sam2_adapter`` (instance masks with ids),
``footprint`` (masks → world polygons), ``pipeline`` (one frame → obstacles), ``service``
(``polyhop service perception``), ``record`` (sim recordings), ``scene`` (MuJoCo scenes),
``train`` (the promptable model), ``bench``. Nothing is imported here: each module pulls in only
what it needs (torch only for ``promptable``).
"""
