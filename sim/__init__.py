"""sim: the MJX tunnel world (tunnels, MAV, sensors, batched closed loop).

Not built yet: the estimators in `jaxheading` come first. Nothing here is imported by them.
"""
