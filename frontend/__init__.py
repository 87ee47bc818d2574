"""SLAM frontend: frame sources, dense matching, Sim(3) tracking, pointmap fusion and keyframes.

Modules: ``config`` (MatchingConfig, TrackingConfig, FrontendConfig with MASt3R-SLAM's defaults), ``matching``
(projective matching, occlusion test, descriptor refinement, match quality), ``tracking`` (Gauss-Newton + Huber
IRLS on ray+distance or pixel+log-depth residuals, TrackStatus), ``fusion`` (pointmap fusion modes), ``keyframes``
(Frame, Keyframe, KeyframeStore), ``tracker`` (the per-frame Tracker component), ``predictor`` (Predictor protocol,
OraclePredictor), ``network`` (the MASt3R adapter), ``prepare`` (FrameRecord -> Frame), ``sources`` (frame readers).
"""
