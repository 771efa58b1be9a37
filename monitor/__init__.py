"""The monitor role: observes a run on the bus and streams it to a Rerun dashboard.

    python -m platoon.monitor --run RUN --connect tcp/127.0.0.1:7447 --out RUNFOLDER
                              [--web] [--viewer]

It subscribes to ``platoon/<run>/**`` and never publishes anything but its liveliness token, so a
monitor that starts late, restarts or dies leaves the platoon undisturbed. Modules:

    quantities.py  the per-tick figures (|h|, |e|, v_B(2), alpha, beta, airspeed) as pure functions
    ticks.py       assembles the messages of one tick (VNF, UAV state, command of every UAV)
    main.py        the role: decode, count refusals, health, batching, its own lag
    dashboard.py   the one module that imports rerun: entities, static geometry, the blueprint
    viewer.py      the Rerun viewers it can start (web on 127.0.0.1, native)
    replay.py      the messages an in-process simulation would put on the bus (tests, benchmark)
"""
