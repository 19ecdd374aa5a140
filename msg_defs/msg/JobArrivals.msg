# New jobs delivered by the job source to one agent. batch_id is unique per source run;
# the agent acknowledges a batch with an ArrivalAck and applies it at most once.
std_msgs/Header header
uint64 batch_id
uint64 tick
uint32 target_agent
Job[] jobs
