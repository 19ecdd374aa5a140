# The delays an agent actually observed in one tick on its incoming links, in ticks:
# its tick minus the tick of the newest measurement it holds from each neighbour.
std_msgs/Header header
uint32 agent_id
uint64 tick
uint32[] neighbors
int32[] delay_ticks
