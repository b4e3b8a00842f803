"""The ROS 2 tests speak DDS on loopback only: every participant they create, in this process
and in the node processes it starts (which inherit the environment), uses the loopback interface
with unicast discovery to 127.0.0.1, so that nothing is sent to or received from another machine.

A ``CYCLONEDDS_URI`` set by the user is kept (their network is theirs to configure)."""

from __future__ import annotations

import os

LOOPBACK_CONFIG = (
    "<CycloneDDS><Domain Id='any'>"
    "<General><Interfaces><NetworkInterface name='lo'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General>"
    "<Discovery><ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>60</MaxAutoParticipantIndex>"
    "<Peers><Peer Address='127.0.0.1'/></Peers></Discovery>"
    "</Domain></CycloneDDS>"
)

os.environ.setdefault("CYCLONEDDS_URI", LOOPBACK_CONFIG)
