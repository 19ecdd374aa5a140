"""Analysis of a recorded lb_consensus run (a rosbag2 bag): metrics, ledgers, estimates, theory.

Pure: numpy, scipy and the package's own pure modules (no rclpy), so a bag is analysed on
any machine. The steps, each a function of the previous one's result:

1. :func:`load_run` reads the bag once (``bags.iter_messages``) into numpy arrays: per agent
   and tick the LoadStamped fields (NaN where a tick is missing), the topology per tick, the
   arrivals and their acks, the transfers and their acks, the completions and the delays
   the agents used. Every message is reduced to a few numbers appended to ``array.array``
   buffers (no per-message Python object is kept), so 10^6 messages fit in well under 1 GB.
2. :func:`metrics`: xbar_t = sum q / sum p, Err(t), |D(t)|, jobs in queue, makespan and
   job sojourn times (the definitions of ``lb_consensus.core.sim``).
3. :func:`ledger`: jobs mode, job by job (every job completed once, queued or in flight;
   double completions, completions by an agent that did not hold it, lost jobs, jobs from
   nowhere; per agent counts against the last LoadStamped). Paper (fluid) mode: the work
   ledger (the fluid protocol creates and destroys work).
   :func:`real_jobs`: a bag with real jobs (submitted by clients, run by workers): every
   accepted copy ended, waiting, running or in transfer, each key's result counted once.
4. :func:`estimates`: delay distribution p_k (per link and overall), link frequencies, the
   measurement noise (from the residual of the published control against the control
   recomputed from the true queues, the delays used and the weights), the network latency.
5. :func:`compare_theory`: measured against averaged trajectories (nominal scenario and the
   scenario rebuilt from the estimates), time to eps-consensus against T(eps), the step
   condition and the paper's assumptions A1-A3.
6. :func:`segments`: the run split at its run-wide parameter changes (the RunTunings of
   ``lb/tuning``), each segment against the averaged model of its own parameters started
   from the loads measured at its first tick, and whether every agent switched on time.
7. ``twin``: the run against the simulator's ensemble of its scenario (band coverage, the
   distance to the averaged model among the replicas', the floor, T(eps) three ways);
   :func:`analyse_ensemble` does all of it for several runs of one scenario together.

Conventions as in ``lb_consensus.core.scenario``: agents 0..n-1, link (source j, target i) means
i hears j; ticks 0..T-1 are the ticks of the LoadStamped in the bag.
"""

from lb_consensus.analysis.compare import (
    A3Assumption, Assumption, Assumptions, Comparison, compare_theory, DelayAssumption, Distance,
    estimated_scenario, LinkAssumption, ModelComparison, Models, NoiseAssumption,
    StepAssumption, TimesToEps, TimeToEps)
from lb_consensus.analysis.estimates import (
    DelayEstimate, EdgeFrequency, Estimates, estimates, Independence, LagCorrelation, Latency,
    LinkDelays, LinkEstimate, NoiseEstimate, NominalNoise, PairCorrelation)
from lb_consensus.analysis.ledger import (
    AgentCheck, BatchCounts, Finding, FindingCounts, FindingLists, FINDINGS, HeldAtEnd,
    JobLedger, JobStates, Ledger, ledger, ledger_states, LedgerStatus, MissingMessages,
    TransferCounts, WorkLedger)
from lb_consensus.analysis.metrics import FinalFigures, Metrics, metrics, Sojourn, SojournStats
from lb_consensus.analysis.realjobs import (FailedCounts, RealAgent, RealDuplicates, RealJobs,
                                            real_jobs, RealSojourn, RealStatus)
from lb_consensus.analysis.run import (AnalysisError, ArrivedJobs, load_run, RealRecords, Run,
                                       Tuning)
from lb_consensus.analysis.segments import (LateSwitch, Segment, segment_scenario, SegmentModel,
                                            segments)
from lb_consensus.analysis.summary import (analyse_ensemble, analyse_run, AnalysisResult,
                                           EnsembleResult, summary_rows)
from lb_consensus.analysis.twin import (Coverage, DistanceRank, Floor, RunFloor, RunTwin,
                                        SimInfo, TimeToEpsRow, Twin, TwinSkipped)

__all__ = ['AnalysisError', 'Run', 'analyse_ensemble', 'analyse_run', 'compare_theory',
           'estimated_scenario',
           'estimates', 'ledger', 'ledger_states', 'load_run', 'metrics', 'real_jobs',
           'segment_scenario', 'segments', 'summary_rows',
           # the results, typed (keys as in ``lb-analyze --json``; report.Numbers is its JSON)
           'AnalysisResult', 'ArrivedJobs', 'Metrics', 'FinalFigures', 'Sojourn',
           'SojournStats', 'Ledger', 'JobLedger', 'WorkLedger', 'AgentCheck', 'BatchCounts',
           'Finding', 'FINDINGS', 'FindingCounts', 'FindingLists', 'HeldAtEnd', 'LedgerStatus',
           'MissingMessages', 'TransferCounts', 'Estimates', 'DelayEstimate', 'EdgeFrequency',
           'Independence', 'LagCorrelation', 'Latency', 'LinkDelays', 'LinkEstimate',
           'NoiseEstimate', 'NominalNoise', 'PairCorrelation', 'Comparison', 'Models',
           'ModelComparison', 'Distance', 'TimeToEps', 'TimesToEps', 'Assumptions',
           'Assumption', 'A3Assumption', 'DelayAssumption', 'LinkAssumption',
           'NoiseAssumption', 'StepAssumption', 'Tuning', 'Segment', 'SegmentModel',
           'LateSwitch', 'EnsembleResult', 'Twin', 'TwinSkipped', 'RunTwin', 'SimInfo',
           'Coverage', 'DistanceRank', 'Floor', 'RunFloor', 'TimeToEpsRow',
           'JobStates', 'RealRecords', 'RealJobs', 'RealStatus', 'FailedCounts',
           'RealDuplicates', 'RealSojourn', 'RealAgent']
