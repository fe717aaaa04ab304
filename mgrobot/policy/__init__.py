"""Grasp policies behind one interface: an observation in, one planned grasp out.

Below both collection and evaluation: :mod:`~mgrobot.policy.base` (what a policy sees and returns),
:mod:`~mgrobot.policy.perception` (object masks from a sensor's depth),
:mod:`~mgrobot.policy.geometry` (the mask geometry the policies share),
:mod:`~mgrobot.policy.registry` (policies by name), and one module per policy, each registering
itself when imported here: :mod:`~mgrobot.policy.random`, :mod:`~mgrobot.policy.antipodal`
(``antipodal``, ``antipodal-oracle``), :mod:`~mgrobot.policy.network` (``network``, ``mag``).
Adding a policy is one module with a :class:`Policy` subclass, its config dataclass and a
:func:`register_policy` call, imported here.
"""

from mgrobot.policy.base import GraspPlan, Policy, PolicyObservation, sensor_seen
from mgrobot.policy.registry import make_policy, policy_names, policy_options, register_policy
from mgrobot.policy.random import RandomConfig, RandomPolicy
from mgrobot.policy.antipodal import AntipodalCandidate, AntipodalConfig, AntipodalOraclePolicy, AntipodalPolicy
from mgrobot.policy.network import NETWORK_POLICIES, RULES, NetworkConfig, NetworkPolicy, load_model

__all__ = ["NETWORK_POLICIES", "RULES", "AntipodalCandidate", "AntipodalConfig", "AntipodalOraclePolicy",
           "AntipodalPolicy", "GraspPlan", "NetworkConfig", "NetworkPolicy", "Policy", "PolicyObservation",
           "RandomConfig", "RandomPolicy", "load_model", "make_policy", "policy_names",
           "policy_options", "register_policy", "sensor_seen"]
