"""The decentralized law, literally: one process per robot over Zenoh (docs/distributed.md).

    agent       one robot's law, safety gate and link (:mod:`fleetctl.agents.agent`)
    world       simulated robots behind Zenoh, with a per-robot watchdog (:mod:`.world`)
    collector   a distributed run reassembled into ticks for the recorder (:mod:`.collector`)
    launch      ``run --dry-run --agents`` on one machine (:mod:`.launch`)
    watch       the live terminal view (:mod:`.watch`)
    wire        key expressions and payloads (:mod:`.wire`)
"""
