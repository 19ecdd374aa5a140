# One job as a client submits it (SubmitJobs).
# key: the client's name for the job, not empty; the same key submitted twice to the
# network is one job (its result counted once).
string key
# Work units (the time the job takes on an agent of productivity 1, in ticks); has_cost
# false: the agent's default (the mean it has measured, else its parameter default_cost).
bool has_cost
float64 cost
# What the worker runs: bytes or UTF-8 text (a command_worker: a JSON command line).
uint8[] payload
