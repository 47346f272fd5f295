"""train: tuning beta and theta_geom (grid, CMA-ES, gradient) and training the CNN.

Not built yet: the estimators in `jaxheading` come first.
"""
