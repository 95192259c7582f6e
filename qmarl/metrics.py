"""The paper's Table IV metrics as the learner reads them from ``infos[...]["factory"]["episode"]``.

The factory's own list is ``factory3d.TABLE4`` (neither package imports the other);
``tests/test_boundaries.py`` checks that the two agree and that the env's infos carry every key
read here.
"""

TABLE4_LABELS = {
    "amr_load": "(a) avg. load of AMR [kg]",
    "warehouse_load": "(b) avg. load of warehouse [kg]",
    "amr_overflow": "(c) overflowed load in AMR [kg]",
    "warehouse_overflow": "(d) overflowed load in warehouse [kg]",
    "amr_underflow": "(e) underflowed load in AMR [kg]",
    "warehouse_underflow": "(f) underflowed load in warehouse [kg]",
    "precision": "(g) avg. precision of load [%]",
    "processing_time": "(h) processing time [min]",
}
TABLE4_KEYS = tuple(TABLE4_LABELS)
# everything the learner reads from an episode's ``infos[agent]["factory"]["episode"]``
EPISODE_KEYS = (*TABLE4_KEYS, "timeouts", "robot_contacts")
# what the robustness experiment (Fig. 5) reads from every round's ``infos[agent]["factory"]``
ROUND_KEYS = ("precision", "qc_requests")
# what `qmarl evaluate` and the demo print
REPORT_LABELS = (
    {"total_reward": "total reward"} | TABLE4_LABELS | {"timeouts": "physics: rounds timed out"}
)
# Fig. 4's nine training curves: the reward, precision and processing time first, then the loads
_FIRST = ("total_reward", "precision", "processing_time")
FIG4_KEYS = (*_FIRST, *(k for k in TABLE4_KEYS if k not in _FIRST))
