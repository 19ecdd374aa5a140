# The parameters in effect in one process, published once it has read them (and again when
# one changes), transient local, so that the bag of a run holds them: parameters_yaml is a
# standard ROS 2 parameter file (node: ros__parameters: ...), one section per node of the
# process (an agent_host has one per agent); `--ros-args --params-file` takes it back.
std_msgs/Header header
string node              # the fully qualified name of the node that published it
string parameters_yaml
