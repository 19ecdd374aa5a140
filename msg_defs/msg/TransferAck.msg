# The receiver's answer to a JobTransfer: accepted means the jobs are now in its queue
# (also sent again for a transfer applied earlier, so a lost ack is repaired by a retry).
std_msgs/Header header
uint64 transfer_id
uint32 sender           # the agent that sent the transfer
uint32 receiver         # the agent that applied it (the one acknowledging)
uint64 tick             # receiver's tick when it applied the transfer
bool accepted
uint32 job_count
float64 work
string reason           # why a transfer was refused; empty when accepted
