"""The learner's side of VDA 5050: the policy as a master control that rebuilds each AMR's
observation from its vehicle's ``state`` and answers with ``order``s (:mod:`.master`), its
MQTT client (:mod:`.mqtt`) and an in-process broker (:mod:`.broker`). The factory is never
imported here: the CLI hands the master control the vehicles' message codec."""

from qmarl.vda5050.broker import EmbeddedBroker
from qmarl.vda5050.master import Fleet, MasterControl
from qmarl.vda5050.mqtt import MqttMaster

__all__ = ["EmbeddedBroker", "Fleet", "MasterControl", "MqttMaster"]
