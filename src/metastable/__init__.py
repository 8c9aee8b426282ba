"""metastable: switching policies for metastable walking of a five-link planar biped.

The library knows nothing of ROS. Angles inside are radians; degrees appear only at the
user-facing edges (command line, files meant for people), as in the paper.
"""

__version__ = "0.1.0"
