# Published once by the launcher (transient local): when tick 0 starts and what runs.
# Every node ticks at start_time + tick * tick_period; a bag holds the scenario through it.
std_msgs/Header header
builtin_interfaces/Time start_time
float64 tick_period     # seconds per tick
uint64 ticks            # ticks to run (0: until stopped)
string scenario_name
string scenario_yaml    # the scenario file's text, as validated by lb_consensus.scenario
string mode             # protocol realisation: 'paper' (fluid) or 'jobs'
