from metastable_launch.testing import _session_shm_janitor, ros_graph  # noqa: F401  (fixtures shared by the node packages)
