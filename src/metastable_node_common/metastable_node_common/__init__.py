"""Process runtime shared by the metastable ROS 2 nodes: see :mod:`metastable_node_common.runtime`.

Import from the submodule (``from metastable_node_common.runtime import run_node``): in the
project's editable venv the package folder is also reachable as a namespace package through the
``src`` path entry, where this ``__init__`` is not executed.
"""
