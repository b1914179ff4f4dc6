"""Pose files to pose series: the readers and the check of which conventions make the data consistent."""
