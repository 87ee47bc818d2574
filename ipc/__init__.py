"""Inter-process communication: the message schema, ZeroMQ transport and the shared keyframe buffer."""
