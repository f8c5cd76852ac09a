"""nemopose: robust category-level 3D object pose estimation with Neural Mesh Models (NeMo).

Data flows one way through the sub-packages::

    data (prepared datasets, synthetic benchmark)
      -> model (backbone features, neural mesh feature banks)
      -> pose (render-and-compare solver)
      -> eval (metrics tables, figures)

``geometry``, ``mesh`` and ``render`` are the shared foundations underneath.
"""

__version__ = "0.1.0"
