"""The synthetic world, the default dataset of m3tr.

* :mod:`m3tr.synth.config`: parameters of the ``generate`` stage (``GenerateConfig``).
* :mod:`m3tr.synth.roads`: procedural road networks with AV2 lane-segment semantics.
* :mod:`m3tr.synth.ground`: gentle terrain shared by map, poses and LiDAR.
* :mod:`m3tr.synth.routes`: ego routes and poses.
* :mod:`m3tr.synth.sensors`: ring-camera calibration, ground texture, camera and LiDAR simulation.
* :mod:`m3tr.synth.av2_writer`: files of the official Argoverse 2 sensor-dataset layout.
* :mod:`m3tr.synth.world`: the whole world end to end (``generate_dataset``).
* :mod:`m3tr.synth.nuscenes_layout`: the same world rewritten in the nuScenes layout.
"""
