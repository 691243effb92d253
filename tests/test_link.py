"""The link model: the one-second token bucket holds its rate in sim time, loss is seeded,
nothing moves while a link is down, buffered cells go out once, and loss plus repair through
the cap converges to the lossless layer (real Intel-lab scans through the agent and merger
cores)."""

import numpy as np
import pytest

from fleetmap.agents.agent import Agent
from fleetmap.agents.config import AgentConfig
from fleetmap.experiments.config import RunConfig
from fleetmap.gridmap.delta import extract_dirty
from fleetmap.gridmap.grid import GridSpec, robot_grid
from fleetmap.gridmap.raycast import ScanIntegrator
from fleetmap.merger.config import MergerConfig
from fleetmap.merger.merger import Merger
from fleetmap.sim.carmen import read_carmen
from fleetmap.sim.link_state import line_of_sight, reachable
from fleetmap.sim.worlds import make_office
from fleetmap.transport.link import DOWN, UP, Budget, LinkConfig, LinkSender, Outbox
from fleetmap.transport.messages import Ack, Delta, Goal, LinkState, Scan

TICK_S = 0.1


def sender(**config) -> LinkSender:
    return LinkSender.for_robot(LinkConfig(**config), TICK_S, seed=3, robot_index=0, direction=UP)


def test_the_bucket_holds_its_rate_in_sim_time_and_no_second_exceeds_the_cap():
    link = sender(cap_bytes_per_s=2000.0)
    payload = bytes(287)  # 300 B with the 13 B overhead
    sent_at = []
    for k in range(600):  # 60 s, offering far more than the cap
        for _ in range(5):
            if link.fits(k, len(payload)):
                link.send(k, "delta", payload)
                sent_at.append(k)
    cost = np.bincount(np.array(sent_at), minlength=600) * 300.0
    windows = np.convolve(cost, np.ones(10), mode="valid")  # every 1 s window, not only aligned
    assert windows.max() <= 2000.0
    assert max(link.bytes_by_second.values()) <= 2000.0
    assert cost.sum() == pytest.approx(60 * 1800.0)  # 6 messages of 300 B fit each second


def test_a_message_larger_than_one_second_of_the_rate_never_fits():
    link = sender(cap_bytes_per_s=2000.0)
    assert not link.fits(0, 1988)
    assert link.fits(0, 1987)
    with pytest.raises(ValueError, match="does not fit"):
        link.send(0, "delta", bytes(1988))


def test_nothing_is_sent_while_the_link_is_down_and_what_was_in_the_air_is_lost():
    link = sender(latency_s=0.3)
    link.send(0, "pose", b"x" * 40)
    link.set_reachable(1, False)
    assert link.room(1) == 0 and not link.fits(1, 1)
    with pytest.raises(ValueError):
        link.send(1, "pose", b"y")
    assert all(link.due(k) == [] for k in range(1, 10))
    assert link.lost_in_air == 1 and link.down_ticks == 1


def test_an_agent_whose_link_is_down_sends_nothing_and_keeps_its_cells(data_dir):
    agent = Agent("r0", AgentConfig(), TICK_S, link=LinkConfig(range_m=10.0))
    link = sender(range_m=10.0)
    for k, (scan, pose) in enumerate(intel_scans(data_dir, 40)):
        link.set_reachable(k, False)
        agent.on_link(LinkState("r0", k, False, 12.0))
        out, _ = agent.step(k, scan, pose, Budget.of(link, k))
        assert out == []
    assert agent.pending_cells > 10_000  # every mapped cell waits for the link


def test_loss_is_seeded_and_close_to_its_probability():
    def losses(seed):
        link = LinkSender.for_robot(LinkConfig(loss=0.3), TICK_S, seed, 1, DOWN)
        for k in range(5000):
            link.send(k, "ack", b"a")
        return link.lost_messages

    n = losses(11)
    assert n == losses(11)  # the same seed drops the same messages
    assert abs(n - 1500) < 3 * np.sqrt(5000 * 0.3 * 0.7)


def test_latency_delays_delivery_by_its_ticks():
    link = sender(latency_s=0.5)
    link.send(3, "goal", b"g")
    assert [link.due(k) for k in range(3, 8)] == [[], [], [], [], []]
    assert link.due(8) == [("goal", b"g")]


def test_an_outbox_keeps_the_newest_goal_and_every_ack_until_there_is_room():
    box = Outbox("r0")
    box.put("goal", Goal("r0", 1, 4, 1.0, 2.0))
    box.put("goal", Goal("r0", 2, 5, 3.0, 4.0))
    box.put("ack", Ack("r0", 2, np.array([7, 8])))
    assert box.take(2, Budget(0.0)) == []
    sent = box.take(3, Budget(1e6))
    assert [ch for ch, _ in sent] == ["ack", "goal"]
    assert Ack.decode(sent[0][1]).seqs.tolist() == [7, 8]
    assert Goal.decode(sent[1][1]).goal_id == 5
    assert box.take(4, Budget(1e6)) == []


def test_capped_deltas_take_the_newest_cells_first():
    grid = robot_grid(GridSpec(0.05))
    integ = ScanIntegrator()
    angles = np.linspace(-np.pi, np.pi, 90, endpoint=False)
    integ.integrate(grid, 0.0, 0.0, 0.0, np.full(90, 2.0), angles, 5.0)
    integ.integrate(grid, 6.0, 0.0, 0.0, np.full(90, 2.0), angles, 5.0)  # the newer scan
    newest = grid["stamp"].max()
    patch = extract_dirty(grid, 200, newest_first=True)
    rows = patch.lattice_cells()[1] - grid.j0
    cols = patch.lattice_cells()[0] - grid.i0
    assert np.all(grid["stamp"][rows, cols] >= newest - 1)  # both marks of the last scan


def intel_scans(data_dir, n):
    """(Scan, corrected pose) of the first n Intel-lab scans, ranges capped at 8 m."""
    log = read_carmen(data_dir / "laser" / "intel" / "intel-corrected.log.gz")
    for k, s in enumerate(log.scans[:n]):
        ranges = np.minimum(np.asarray(s.ranges_m, float), 8.0)
        yield Scan("r0", k, ranges, -np.pi / 2, np.pi / (ranges.size - 1), 8.0, s.pose), s.pose


def run_through_links(data_dir, n_scans, link_config, blackout=range(0), send_submaps=False):
    """An agent and the merger core joined by an uplink and a downlink in sim time, one scan
    per tick, the link down during the blackout ticks; after the scans, ticks go on until the
    agent has nothing pending (at most 3000). Returns (agent, merger, uplink, every delta)."""
    agent = Agent("r0", AgentConfig(send_submaps=send_submaps), TICK_S, link=link_config)
    merger = Merger(["r0"], MergerConfig(), TICK_S, {"r0": (0.0, 0.0, 0.0)})
    up = LinkSender.for_robot(link_config, TICK_S, 5, 0, UP)
    down = LinkSender.for_robot(link_config, TICK_S, 5, 0, DOWN)
    box = Outbox("r0")
    deltas = []
    scans = list(intel_scans(data_dir, n_scans))
    pose = scans[0][1]
    for k in range(n_scans + 3000):
        if k >= n_scans and agent.pending_cells == 0:
            break
        scan, pose = scans[k] if k < n_scans else (None, pose)
        state = LinkState("r0", k, k not in blackout, 0.0)
        up.set_reachable(k, state.reachable)
        down.set_reachable(k, state.reachable)
        agent.on_link(state)
        out, _ = agent.step(k, scan, pose, Budget.of(up, k))
        for channel, msg in out:
            up.send(k, channel, msg.encode())
        for channel, payload in up.due(k):
            if channel == "delta":
                deltas.append(Delta.decode(payload))
                merger.on_delta(deltas[-1])
        for _robot, channel, msg in merger.tick(k)[0]:
            if channel == "ack":
                box.put(channel, msg)
        for _, payload in box.take(k, Budget.of(down, k)):
            down.send(k, "ack", payload)
        for _, payload in down.due(k):
            agent.on_ack(Ack.decode(payload))
    return agent, merger, up, deltas


def layer_equals_grid(agent, merger):
    """Whether the merger's layer equals the map as the robot's sent cells make it."""
    g, layer = agent.published_map(), merger.layers["r0"]
    i0, j0, i1, j1 = g.bounds
    layer.ensure(i0, j0, i1 - 1, j1 - 1)
    r, c = j0 - layer.j0, i0 - layer.i0
    h, w = g.shape
    known = g["known"] > 0
    return np.array_equal(layer["known"][r : r + h, c : c + w] > 0, known) and np.array_equal(
        layer["value"][r : r + h, c : c + w][known], g["value"][known]
    )


@pytest.mark.slow
@pytest.mark.parametrize("send_submaps", [False, True], ids=["map", "submaps"])
def test_loss_and_repair_through_the_cap_converge_to_the_lossless_layer(data_dir, send_submaps):
    link = LinkConfig(cap_bytes_per_s=2000.0, loss=0.3)
    agent, merger, up, deltas = run_through_links(data_dir, 300, link, send_submaps=send_submaps)
    assert agent.pending_cells == 0
    assert up.lost_messages > 10  # losses happened and were repaired
    assert layer_equals_grid(agent, merger)
    assert up.max_second_bytes() <= 2000.0
    assert max(len(d.encode()) for d in deltas) <= 2000.0 - link.overhead_bytes


@pytest.mark.slow
@pytest.mark.parametrize("send_submaps", [False, True], ids=["map", "submaps"])
def test_cells_buffered_while_the_link_was_down_are_sent_once(data_dir, send_submaps):
    link = LinkConfig(range_m=10.0)  # reachability only: no cap, no loss
    agent, merger, _, deltas = run_through_links(
        data_dir, 200, link, blackout=range(5, 200), send_submaps=send_submaps
    )
    assert layer_equals_grid(agent, merger)
    assert [d for d in deltas if 5 <= d.tick < 200] == []
    after = [d for d in deltas if d.tick >= 200]
    cells = np.concatenate(
        [
            ((d.submap + 1) * 2**21 + d.j_min + d.index // d.width + 2**20) * 2**21
            + d.i_min
            + d.index % d.width
            + 2**20
            for d in after
        ]
    )
    assert np.unique(cells).size == cells.size  # each buffered cell of a submap went out once
    assert cells.size * 3 < agent.cells_updated  # though cells changed many times while away


def test_reachability_uses_range_and_line_of_sight_through_the_truth():
    truth = make_office((30.0, 20.0), seed=0)
    free = np.argwhere(~truth.occupied)
    r, c = free[len(free) // 2]
    base = ((c + truth.i0 + 0.5) * truth.resolution_m, (r + truth.j0 + 0.5) * truth.resolution_m)
    up, distance = reachable(truth, base, (base[0] + 0.3, base[1]), 10.0, True)
    assert up and distance == pytest.approx(0.3)
    assert reachable(truth, base, (base[0] + 11.0, base[1]), 10.0, False)[0] is False
    # across the outer wall there is no line of sight at any range
    assert not line_of_sight(truth, (1.0, 1.0), (1.0, -5.0))


def test_link_settings_are_checked_with_the_key_named():
    with pytest.raises(ValueError, match="link.loss"):
        LinkConfig(loss=1.0)
    with pytest.raises(ValueError, match="link.cap_bytes_per_s"):
        LinkConfig(cap_bytes_per_s=-1.0)
    with pytest.raises(ValueError, match="run.encoding scan"):
        RunConfig().replace(run={"encoding": "scan"}, link={"loss": 0.1})
    with pytest.raises(ValueError, match="cannot be split"):
        RunConfig().replace(run={"encoding": "full"}, link={"cap_bytes_per_s": 2000.0})
    with pytest.raises(ValueError, match="ack_timeout_s"):
        RunConfig().replace(link={"latency_s": 1.5})
    with pytest.raises(ValueError, match="unknown key 'link.bandwidth'"):
        RunConfig().replace(link={"bandwidth": 3})


@pytest.mark.slow
@pytest.mark.parametrize("send_submaps", [False, True], ids=["map", "submaps"])
def test_quantized_deltas_decode_to_the_quantized_grid_and_skip_unchanged_steps(
    data_dir, send_submaps
):
    def run(step):
        config = AgentConfig(value_step=step, send_submaps=send_submaps)
        agent = Agent("r0", config, TICK_S)
        merger = Merger(["r0"], MergerConfig(), TICK_S, {"r0": (0.0, 0.0, 0.0)})
        cells = n_bytes = 0
        scans = list(intel_scans(data_dir, 200))
        for k in range(230):
            scan, pose = scans[k] if k < 200 else (None, scans[-1][1])
            for channel, msg in agent.step(k, scan, pose)[0]:
                if channel == "delta":
                    payload = msg.encode()
                    n_bytes, cells = n_bytes + len(payload), cells + msg.index.size
                    merger.on_delta(Delta.decode(payload))
                    agent.on_ack(Ack("r0", k, np.array([msg.seq])))
        return agent, merger, cells, n_bytes

    exact_agent, exact_merger, exact_cells, exact_bytes = run(1)
    agent, merger, cells, n_bytes = run(8)
    assert layer_equals_grid(exact_agent, exact_merger)
    # The merger holds each grid the robot sends (its map, or each submap) as quantized,
    # within half a step of the robot's.
    if send_submaps:
        held = merger.maps["r0"].submaps
        assert sorted(held) == list(range(len(agent.slam.submaps))) and len(held) >= 2
        pairs = [(g, held[k]) for k, g in enumerate(agent.slam.submaps)]
    else:
        pairs = [(agent.grid, merger.layers["r0"])]
    for g, layer in pairs:
        i0, j0, i1, j1 = g.bounds
        layer.ensure(i0, j0, i1 - 1, j1 - 1)
        r, c = j0 - layer.j0, i0 - layer.i0
        known = g["known"] > 0
        mirrored = layer["value"][r : r + g.shape[0], c : c + g.shape[1]][known]
        np.testing.assert_array_equal(mirrored, np.round(g["value"][known] / 8) * 8)
        assert np.abs(mirrored - g["value"][known]).max() <= 4
    assert cells < exact_cells and n_bytes < exact_bytes  # steps that did not change: not sent


def test_a_lossy_link_repeats_the_status_every_period_so_a_lost_one_is_repaired():
    def statuses(link):
        agent = Agent("r0", AgentConfig(), TICK_S, link=link)
        return sum(
            ch == "status" for k in range(50) for ch, _ in agent.step(k, None, (0.0, 0.0, 0.0))[0]
        )

    assert statuses(LinkConfig()) == 1  # only when it changes
    assert statuses(LinkConfig(loss=0.1)) == 5  # and once per publish period


def test_a_robot_out_of_reach_returns_and_holds_in_reach_until_its_cells_are_delivered(data_dir):
    agent = Agent("r0", AgentConfig(), TICK_S, link=LinkConfig(range_m=10.0, hold_pending_cells=0))
    scans = list(intel_scans(data_dir, 30))
    for k, (scan, pose) in enumerate(scans):  # in reach at first, then out of it
        agent.on_link(LinkState("r0", k, k < 12, 0.0))
        agent.step(k, scan, pose, Budget(1e9) if k < 12 else Budget(0.0))
    assert agent.returning and agent.state == "driving" and agent.pending_cells > 0
    back = agent.goal.xy
    assert back is not None
    agent.on_link(LinkState("r0", 30, True, 0.0))  # in reach again
    agent.on_goal(Goal("r0", 30, 7, 50.0, 50.0))  # the merger's next goal must wait
    assert agent.state == "reached" and agent.goal.goal_id != 7
    for k in range(30, 41):  # the next publish period (tick 40) sends the backlog
        out, cmd = agent.step(k, None, scans[-1][1], Budget(1e9))
        assert (cmd.v_mps, cmd.w_radps) == (0.0, 0.0)  # holds while its cells go out
        assert agent.returning
        for ch, m in out:
            if ch == "delta":
                agent.on_ack(Ack("r0", k, np.array([m.seq])))
    agent.step(41, None, scans[-1][1], Budget(1e9))
    assert agent.pending_cells == 0 and agent.state == "idle" and not agent.returning
