"""The pure core: scenario, protocol, topology, workload, jobs, simulator, theory, the
agent's logic and its journal. numpy and scipy only: no rclpy, nothing from outside core/."""
