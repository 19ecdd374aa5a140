# What a worker reports of one job of an ExecuteJob goal.
uint8 SUCCEEDED=0
uint8 FAILED=1
uint8 TIMED_OUT=2
uint8 CANCELLED=3
uint64 job_id
string key
uint8 status
int32 exit_code          # a command's exit code (0 for a sleep, -1 when none ran)
string reason            # why it failed / was refused, empty on success
builtin_interfaces/Time started
builtin_interfaces/Time finished
uint64 output_bytes      # size of what the job wrote (stdout + stderr of a command)
