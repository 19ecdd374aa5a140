cmake_minimum_required(VERSION 3.8)
project(lb_consensus_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(action_msgs REQUIRED)

set(msg_files
  "msg/Job.msg"
  "msg/LoadStamped.msg"
  "msg/JobTransfer.msg"
  "msg/TransferAck.msg"
  "msg/TopologyUpdate.msg"
  "msg/JobArrivals.msg"
  "msg/ArrivalAck.msg"
  "msg/JobsCompleted.msg"
  "msg/LinkDelay.msg"
  "msg/RunControl.msg"
  "msg/TransferRequest.msg"
  "msg/RunTuning.msg"
  "msg/NodeParameters.msg"
  "msg/JobSubmission.msg"
  "msg/JobOutcome.msg"
  "msg/JobResult.msg"
  "srv/SubmitJobs.srv"
  "action/ExecuteJob.action"
)

rosidl_generate_interfaces(${PROJECT_NAME}
  ${msg_files}
  DEPENDENCIES builtin_interfaces std_msgs action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
