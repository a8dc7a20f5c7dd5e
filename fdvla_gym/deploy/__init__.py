"""Deploy any agent to a robot: policy server / client, chunk executor, robots, safety, runtime.

Layout::

    codec.py     msgpack + numpy arrays in openpi's encoding (no pickle)
    server.py    PolicyServer (websockets; metadata frame, infer / reset / ping, server timing)
    client.py    RemoteAgent: the same reset / act / act_chunk as a local agent
    policy.py    the one chunk rule and the server metadata of an agent
    executor.py  ChunkExecutor: sync / async chunks, due ticks, past-due drop, hold-still
    robots/      Robot interface; SimRobot; UR5eRTDERobot (+ fakes for tests); cameras
    safety.py    SafetyLayer (limits, watchdog, latched stops, explicit re-arm) - not safety-rated
    runtime.py   DeployRuntime (the 20 Hz loop with subscriber hooks)
    record.py    EpisodeRecorder (LeRobot v3 datasets of deployed episodes)
    cli.py       ``fdvla-gym serve`` and ``fdvla-gym deploy``

Submodules are imported on use so that ``import fdvla_gym.deploy`` stays light.
"""
