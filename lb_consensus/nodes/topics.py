"""Topic names of an lb_consensus system: one place, so nodes, tools and tests agree."""

from __future__ import annotations

__all__ = [
    'ARRIVAL_ACK_TOPIC', 'CONTROL_TOPIC', 'DIAGNOSTICS_TOPIC', 'PARAMETERS_TOPIC', 'PREFIX',
    'TOPOLOGY_TOPIC', 'TUNING_TOPIC',
    'load_topic', 'transfer_topic', 'transfer_ack_topic', 'request_topic', 'arrivals_topic',
    'completed_topic', 'delay_topic', 'RESULTS_TOPIC', 'submit_service', 'execute_action',
    'submitted_topic', 'started_topic', 'requeued_topic',
]

PREFIX = 'lb/'  # every topic of an lb_consensus system starts with it (the recorder's filter)
TOPOLOGY_TOPIC = 'lb/topology'
CONTROL_TOPIC = 'lb/control'
ARRIVAL_ACK_TOPIC = 'lb/arrival_ack'
TUNING_TOPIC = 'lb/tuning'  # RunTuning: run-wide changes from a named tick (run_coordinator)
PARAMETERS_TOPIC = 'lb/parameters'  # NodeParameters: the parameters in effect, per process
RESULTS_TOPIC = 'lb/results'  # JobResult: one per real job that ended (every agent publishes)
# diagnostic_msgs/DiagnosticArray, one status per agent at 1 Hz: the absolute topic every
# ROS 2 diagnostics tool reads (the run's namespace is in each status' name)
DIAGNOSTICS_TOPIC = '/diagnostics'


def load_topic(agent_id: int) -> str:
    """Topic on which agent ``agent_id`` publishes its LoadStamped every tick."""
    return f'lb/agent_{agent_id}/load'


def transfer_topic(receiver: int) -> str:
    """Topic on which agent ``receiver`` takes JobTransfer messages addressed to it."""
    return f'lb/agent_{receiver}/transfer'


def transfer_ack_topic(sender: int) -> str:
    """Topic on which agent ``sender`` takes the TransferAck for its transfers."""
    return f'lb/agent_{sender}/transfer_ack'


def request_topic(giver: int) -> str:
    """Topic on which agent ``giver`` takes TransferRequest (pull) messages addressed to it."""
    return f'lb/agent_{giver}/request'


def arrivals_topic(agent_id: int) -> str:
    """Topic on which agent ``agent_id`` takes its JobArrivals from the job source."""
    return f'lb/agent_{agent_id}/arrivals'


def completed_topic(agent_id: int) -> str:
    """Topic on which agent ``agent_id`` reports the ids of the jobs it completed."""
    return f'lb/agent_{agent_id}/completed'


def delay_topic(agent_id: int) -> str:
    """Topic on which agent ``agent_id`` reports the delays it observed on its links."""
    return f'lb/agent_{agent_id}/delay'


def submit_service(agent_id: int) -> str:
    """Service (SubmitJobs) on which agent ``agent_id`` accepts real jobs from clients."""
    return f'lb/agent_{agent_id}/submit'


def execute_action(agent_id: int) -> str:
    """Action (ExecuteJob) that agent ``agent_id``'s worker serves and the agent calls."""
    return f'lb/agent_{agent_id}/execute'


def submitted_topic(agent_id: int) -> str:
    """JobArrivals: the real jobs agent ``agent_id`` accepted (a batch per submission)."""
    return f'lb/agent_{agent_id}/submitted'


def started_topic(agent_id: int) -> str:
    """JobsCompleted-typed: the ids of the real jobs agent ``agent_id`` gave its worker."""
    return f'lb/agent_{agent_id}/started'


def requeued_topic(agent_id: int) -> str:
    """JobsCompleted-typed: real jobs back to waiting after a lost execution."""
    return f'lb/agent_{agent_id}/requeued'
