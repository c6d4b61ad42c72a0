"""The nodes' parameters as `ros2 param` tools see them, and their timers under use_sim_time."""
from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rosgraph_msgs.msg import Clock

from fastadapt_ros import ros_interface as ri
from fastadapt_ros.make_checkpoint import make_untrained_checkpoint
from fastadapt_ros.policy_node import PolicyNode
from fastadapt_ros.wire_format import Transition, transition_label
from probe import TransitionDriver
from ros_harness import wait_for
from sim_bridge.sim_node import SimNode

ROOT = Path(__file__).resolve().parents[1]


def call(client, request):
    assert client.wait_for_service(timeout_sec=20), f"{client.srv_name} not offered"
    future = client.call_async(request)
    wait_for(future.done, 20, f"{client.srv_name} to answer")
    return future.result()


def dump_and_describe(ros, node_name: str) -> tuple[dict, dict]:
    """What `ros2 param dump` and `ros2 param describe` get: every parameter's value and descriptor."""
    tool = ros.start(Node, node_name="param_tool")
    names = call(tool.create_client(ListParameters, f"/{node_name}/list_parameters"),
                 ListParameters.Request()).result.names
    values = call(tool.create_client(GetParameters, f"/{node_name}/get_parameters"),
                  GetParameters.Request(names=names)).values
    descriptors = call(tool.create_client(DescribeParameters, f"/{node_name}/describe_parameters"),
                       DescribeParameters.Request(names=names)).descriptors
    assert len(values) == len(names) == len(descriptors)
    unset = [n for n, v in zip(names, values) if v.type == ParameterType.PARAMETER_NOT_SET]
    assert not unset, f"parameters without a value (they vanish from a dump): {unset}"
    ros.stop(tool)
    return ({n: parameter_value_to_python(v) for n, v in zip(names, values)},
            {n: d for n, d in zip(names, descriptors)})


def same(a, b) -> bool:
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    if isinstance(a, (list, tuple)) or hasattr(a, "tolist"):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(list(a), list(b)))
    return a == b


@pytest.mark.parametrize("node_class,node_name", [(PolicyNode, "policy_node"), (SimNode, "sim_node")])
def test_every_parameter_dumps_describes_and_loads_back_from_the_dump(ros, tmp_path, node_class, node_name):
    overrides = []
    if node_class is PolicyNode:
        path = make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors")
        overrides = [Parameter("checkpoint", value=str(path))]
    else:
        overrides = [Parameter("env", value="Gridworld"), Parameter("min_subscribers", value=5)]  # it only waits
    ros.start(node_class, parameter_overrides=overrides)
    values, descriptors = dump_and_describe(ros, node_name)
    assert {"use_sim_time"} < set(values)
    own = [n for n in values if n != "use_sim_time"]
    assert all(descriptors[n].description for n in own), "every parameter says what it does"
    # Written as `ros2 param dump` writes it, then read back by a fresh node from --params-file.
    dump = tmp_path / "params.yaml"
    dump.write_text(yaml.safe_dump({f"/{node_name}": {"ros__parameters": values}}))
    again = ros.start(node_class, cli_args=["--ros-args", "--params-file", str(dump)])
    for name, value in values.items():
        assert same(again.get_parameter(name).value, value), name


def test_parameters_have_ranges_and_refuse_values_outside_them(ros, tmp_path):
    path = make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors")
    policy = ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(path))])
    sim = ros.start(SimNode, parameter_overrides=[Parameter("env", value="Gridworld"),
                                                  Parameter("min_subscribers", value=5)])
    for node, name, bad in ((policy, "stall_timeout_s", -5.0), (policy, "belief_log_period", -1),
                            (sim, "resend_period_s", -1.0), (sim, "wait_warning_s", 0.0),
                            (sim, "resend_period_s", 0.05),  # faster than the sim checks on its wait
                            (sim, "max_episodes", -3)):
        descriptor = node.describe_parameter(name)
        assert descriptor.floating_point_range or descriptor.integer_range, name
        before = node.get_parameter(name).value
        result = node.set_parameters([Parameter(name, value=bad)])[0]
        assert not result.successful and "out of range" in result.reason, (name, result.reason)
        assert node.get_parameter(name).value == before
    with pytest.raises(InvalidParameterValueException, match="stall_timeout_s"):
        ros.start(PolicyNode, parameter_overrides=[Parameter("checkpoint", value=str(path)),
                                                   Parameter("stall_timeout_s", value=-5.0)])


def test_an_out_of_range_parameter_at_start_up_is_one_line(ros_domain, tmp_path):
    path = make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors")
    run = subprocess.run([sys.executable, "-m", "fastadapt_ros.policy_node", "--ros-args", "-p", f"checkpoint:={path}",
                          "-p", "stall_timeout_s:=-5.0"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = [line for line in (run.stdout + run.stderr).splitlines() if line.strip()]
    assert run.returncode == 1 and len(lines) == 1 and "cannot start" in lines[0] and "out of range" in lines[0], lines


class FastClock(Node):
    """Publishes /clock running 200 times faster than the wall clock, until ``paused``."""

    def __init__(self, **kwargs):
        super().__init__("fast_clock", **kwargs)
        self.pub = self.create_publisher(Clock, "/clock", ri.CLOCK_QOS)
        self.sim_seconds, self.paused = 0.0, False
        self.create_timer(0.005, self._tick)

    def _tick(self):
        if not self.paused:
            self.sim_seconds += 1.0
            msg = Clock()
            msg.clock.sec = int(self.sim_seconds)
            self.pub.publish(msg)


def test_with_use_sim_time_watchdog_and_diagnostics_keep_wall_clock_time(ros, tmp_path):
    path = make_untrained_checkpoint("Gridworld", tmp_path / "g.safetensors")
    clock = ros.start(FastClock)
    policy = ros.start(PolicyNode, parameter_overrides=[
        Parameter("checkpoint", value=str(path)), Parameter("use_sim_time", value=True),
        Parameter("diagnostics_period_s", value=0.5), Parameter("stall_timeout_s", value=0.3)])
    driver = ros.start(TransitionDriver, env_info=None)
    wait_for(lambda: driver.transition_pub.get_subscription_count() == 1
             and policy.diagnostics_pub.get_subscription_count() >= 1, 20, "driver matched to policy_node")
    wait_for(lambda: policy.get_clock().now().nanoseconds > 0, 10, "sim time at the policy node")
    n = len(driver.diagnostics)
    wait_for(lambda: len(driver.diagnostics) >= n + 2, 10, "two diagnostics")
    start_count, start_wall = len(driver.diagnostics), time.monotonic()
    wait_for(lambda: time.monotonic() - start_wall > 2.0, 5, "two seconds")
    assert len(driver.diagnostics) - start_count <= 6, "diagnostics run on sim time"

    # Paused sim: no /clock and no transitions. The stall must still be seen.
    label = transition_label(("x", "y"))
    driver.send(Transition(0, 0, 0, 0, 0.0, False, False, True, True, [0.0, 0.0], 5), label)
    wait_for(lambda: 0 in driver.actions, 10, "the first action")
    clock.paused = True
    wait_for(lambda: any(d["message"].startswith("stalled") for d in driver.diagnostics), 10,
             "the stall while sim time stands still")
