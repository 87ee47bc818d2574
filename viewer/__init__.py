"""The browser viewer (viser): the live map, trajectory, panels and controls.

Modules: ``config`` (ViewerConfig), ``state`` (plain data the viewer draws), ``convert`` and ``thinning`` (pure
maths: poses to viser nodes, which points to draw), ``scene`` (MapScene: clouds, frustums, trajectory, current
camera), ``panels`` (images, statistics, tuning plot), ``controls`` (run commands, export, display options),
``server`` (Viewer: all of it on one viser server), ``live`` (LiveViewer: the bus component, newest state only),
``worker`` (the viewer process), ``run_files`` and ``cli`` (``online3r-view OUTDIR``), ``browser`` (headless
Chromium for tests and screenshots), ``ply``, ``overhead`` (does the viewer slow the tracker?).
"""
