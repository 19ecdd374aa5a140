# The directed links open in one tick: link k carries measurements from
# source_agents[k] to target_agents[k] (the paper's (j, i) in E_t: i hears j) and,
# for the jobs mode, transfers in either direction between them.
std_msgs/Header header
uint64 tick
uint32[] source_agents
uint32[] target_agents
