# A pull: agent `requester` heard that `giver` is more loaded on the link giver -> requester
# and asks it for `work` work units; the giver answers with a JobTransfer (or nothing).
std_msgs/Header header
uint32 requester
uint32 giver
uint64 tick             # requester's tick when the flow was decided
float64 work
