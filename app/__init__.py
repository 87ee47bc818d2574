"""The Online3R application: ``online3r-app`` (CLI, run configuration, process orchestration, outputs).

Processes of a run (``app.runtime``; ``--single-process`` runs the same components in this process, ``app.single``):

==========  ==========================  =====================================================================
role        module                      does
==========  ==========================  =====================================================================
main        ``app.runtime``             broker (message bus), handshake, monitoring, outputs
ingest      ``frontend.ingest``         read + resize frames, bounded queue ahead of the tracker
tracker     ``frontend.worker``         network, matching, tracking, fusion, keyframes; owns the keyframe buffer
backend     ``backend.worker``          keyframe graph, global optimisation, relocalisation
tuner       ``tuner.worker``            online prompt tuning
viewer      ``viewer.worker``           browser viewer (viser)
==========  ==========================  =====================================================================

Every worker builds its predictor with ``frontend.network.make_predictor`` (network or oracle) and sets its torch
CPU threads at start from ``runtime.<role>_threads`` (``ipc.config.RuntimeConfig``; default: the tracker every
core, backend / tuner / viewer / ingestion one each; ``--single-process`` uses the tracker's count). The tracker
takes prompt versions only through ``model.prompt_version.TrackerPrompt`` (validated, whole versions, swapped
between frames).

Messages: ``ipc.schema`` (who sends what on which socket). Lifecycle and exit codes: ``app.lifecycle``
(0 ok, 1 internal error or a dead tracker / backend / ingestion, 2 bad input, 130 interrupted). Outputs:
``app.outputs``. Remote tuner / viewer over ``tcp://``: ``app.remote``. Benchmarks: ``app.bench``
(``online3r-bench``).
"""
