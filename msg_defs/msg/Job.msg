# One job: the unit that is queued, transferred and completed.
# id is unique in a run (assigned by the job source); complexity is the work it needs,
# in work units (time to serve it on an agent of productivity p = 1).
uint64 id
float64 complexity
# When the job entered the system (the job source's clock) and the tick it arrived in.
builtin_interfaces/Time arrival_stamp
uint64 arrival_tick
# A real job (submitted with lb-submit / SubmitJobs; empty for the scenario's simulated
# jobs): the client's key (one job per key in the network: a second result for a key is a
# duplicate), the executions started so far, and what the worker runs.
string key
uint32 attempts
uint8[] payload
