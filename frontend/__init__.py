"""SLAM frontend: frame sources, dense matching, Sim(3) tracking, pointmap fusion and keyframes."""
