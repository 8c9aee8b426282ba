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
What the metastable ROS 2 nodes share; import from the submodules.

- :mod:`.runtime`: the life of a node process (signals, executor, spin loop, ``run_node``);
- :mod:`.node`: :class:`~.node.LoopNode`, the nodes' base class (described parameters, error
  reports on /diagnostics, stamp keys);
- :mod:`.loop`: rclpy QoS profiles from the library's one definition
  (:mod:`metastable.online.names`);
- :mod:`.provenance`: publisher GIDs and the run's trust folder;
- :mod:`.cdr`: ``metastable_msgs/StepMotion`` as CDR bytes, written and read without rclpy's
  message objects (the simulator's motion publish, the recorder's reading of it);
- :mod:`.package_checks`: package.xml against the imports (for the packages' tests).
"""
