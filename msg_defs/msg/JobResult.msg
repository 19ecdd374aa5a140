# The result of one real job, published by the agent that ran it (topic lb/results) and
# recorded. lb-analyze counts a key's first success once; a further result for the same key
# is a duplicate (at-least-once execution, exactly-once counting).
uint8 SUCCEEDED=0
uint8 FAILED=1
uint8 TIMED_OUT=2
uint8 CANCELLED=3
std_msgs/Header header
uint64 job_id
string key
uint32 agent_id
string worker
uint8 status
uint32 attempts
string reason
int32 exit_code
builtin_interfaces/Time submitted
builtin_interfaces/Time started
builtin_interfaces/Time finished
float64 cost             # the cost the job was queued with (work units)
float64 measured_cost    # work units measured: (finished - started) / tick period * p_i
uint64 output_bytes
