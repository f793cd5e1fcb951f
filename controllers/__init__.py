"""Consensus NMPC with IO linearisation and DTCBFs for nonholonomic WMR formations.

``ConsensusNMPC(scenario, profile="corrected", solver="sqp")`` is a policy for
:mod:`formation_env` (``act(observations) -> actions``). Layers: :mod:`controllers.channel`
(messages between robots), :mod:`controllers.formation` (formation NLP, Eq. 38–49),
:mod:`controllers.virtual` (virtual unicycles), :mod:`controllers.tracking` (IO linearisation and the
tracking NMPC-β that turns the virtual follower into wheel torques on the ``dynamic`` plant),
:mod:`controllers.config` (profiles, weights, solver back-ends).
"""

from .channel import Message, MessageChannel
from .config import FormationWeights, NMPCConfig, SolverConfig, TrackingWeights
from .formation import FormationProblem, LocalData
from .nmpc import ConsensusNMPC
from .tracking import TrackingProblem
from .virtual import VirtualUnicycle

__all__ = [
    "ConsensusNMPC",
    "FormationProblem",
    "FormationWeights",
    "LocalData",
    "Message",
    "MessageChannel",
    "NMPCConfig",
    "SolverConfig",
    "TrackingProblem",
    "TrackingWeights",
    "VirtualUnicycle",
]
