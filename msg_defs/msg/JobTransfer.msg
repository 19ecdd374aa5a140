# Jobs moved from one agent to a neighbour. The sender keeps the jobs until the receiver
# acknowledges transfer_id; the receiver applies a transfer_id at most once.
std_msgs/Header header
uint64 transfer_id      # unique per sender: (sender, transfer_id) names the transfer
uint32 sender
uint32 receiver
uint64 tick             # sender's tick when the transfer was decided
uint32 attempt          # 0 for the first send, then 1, 2, ... for retries
uint64 acked_below      # every transfer_id < this from this sender is acknowledged: forget them
Job[] jobs
