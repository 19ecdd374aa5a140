# A run-wide change of the protocol, published by the run coordinator (transient local, every
# change kept): every agent applies it from the start of tick from_tick (its step of that tick
# and after), so that the whole network switches at the same tick, as the averaged model
# assumes. A field that is not changed keeps its value: NaN for the floats, -1 for
# redistribution. lb-analyze splits the run at from_tick and compares each segment with the
# averaged model of its own parameters.
std_msgs/Header header
uint32 sequence          # 1, 2, ... per run (an agent applies each once, in order)
uint64 from_tick         # the first tick whose step uses the new values
float64 step_size        # the new constant step alpha (NaN: unchanged)
int8 redistribution      # 1 on, 0 off (the baseline), -1 unchanged
float64 fault_drop       # the new injected loss probability in [0, 1) (NaN: unchanged)
float64 fault_duplicate  # the new injected duplication probability in [0, 1) (NaN: unchanged)
string requested_by      # who asked (the parameter client's node, or 'run_coordinator')
