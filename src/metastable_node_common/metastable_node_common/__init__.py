# Copyright 2026 metastable developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
Process runtime shared by the metastable ROS 2 nodes: see :mod:`metastable_node_common.runtime`.

Import from the submodule (``from metastable_node_common.runtime import run_node``): in the
project's editable venv the package folder is also reachable as a namespace package through the
``src`` path entry, where this ``__init__`` is not executed.
"""
