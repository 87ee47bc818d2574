"""SLAM backend: keyframe graph, global optimisation, loop closure and relocalisation."""
