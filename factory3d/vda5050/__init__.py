"""The factory's AMRs as VDA 5050 vehicles (JSON over MQTT): messages validated against the
official schemas, the route graph, a seeded link model and the digital twin. No learner here:
the master control that drives these vehicles is the learner's (``qmarl.vda5050``)."""

from factory3d.vda5050.graph import RouteGraph
from factory3d.vda5050.link import FALLBACKS, Link, LinkError
from factory3d.vda5050.messages import MessageError, parse_topic, topic, validate
from factory3d.vda5050.twin import FleetTwin, Outgoing, TwinStats

__all__ = [
    "FALLBACKS",
    "FleetTwin",
    "Link",
    "LinkError",
    "MessageError",
    "Outgoing",
    "RouteGraph",
    "TwinStats",
    "parse_topic",
    "topic",
    "validate",
]
