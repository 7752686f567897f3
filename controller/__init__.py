"""The runtime library: what runs the robot, with no command line of its own.

Rooms (docs/architecture.md): ``loop/`` the deterministic control cycle, ``learning/`` the
learner process and what feeds it, ``models/`` the learned networks and their files,
``records/`` what a run writes; at the top the vocabulary they share: the rig file
(``rig_config``), constant-curvature kinematics, trajectories, the paper's metrics and the
loop's modes. Imports point down only: loop > learning > models > records > the top modules.
"""
