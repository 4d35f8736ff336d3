"""
Soak benchmark: a live stream of several bodies into the running nodes for minutes.

Starts ``skeleton_ingest`` and ``recognizer`` as processes (as ``ros2 run`` would), publishes
the bundled 30 Hz demo motion for ``--bodies`` bodies (default 2; each its own phase of the
motion) at ``--rate`` Hz (default 30; other rates resample the motion by linear
interpolation of the joints, so it keeps its speed) with live time stamps (best-effort
sensor-data QoS, as a tracker does), and samples every ``--sample-s`` seconds the resident
set size of both processes and the recognizer's step times (from ``ModePosterior``). Prints
RSS over time, its growth after the warm-up, step-time percentiles in the first and the last
minute, and the recognizers' own frame counts from /diagnostics (after the stream, once
their queues drained): frames stepped (every observation used, folded or not) versus
published, frames dropped, observations per step and the fewest particles a body ran with
(the recognizer folds the frames that wait into its next step and cuts particles only when
that cannot keep up, :mod:`ocr_nodes.core.recognition.realtime`). One posterior is
published per step, so posteriors / frames is the share of frames with a step of their own.
With ``--per-body`` each body gets its own recognizer process (namespace ``/body<id>``,
parameter ``body_id``), as the ROS graph runs them across cores or machines. Prints the CPU
time each process used while the stream ran (as a share of one core: with every core busy
the step times are those of a shared machine), the CPU model and the load average (the
figures depend on the host and on what else runs).

    ocr bench soak [--duration 600] [--particles 50] [--bodies 2] [--per-body] [--rate 30]
                   [--json]
"""
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
from ocr_nodes.core.files.resources import shipped_file


def rss_mb(pid):
    """Return the resident set size of a process in MiB (NaN if it is gone)."""
    try:
        with open(f'/proc/{pid}/status') as f:
            for line in f:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float('nan')


def cpu_seconds(pid):
    """Return the CPU time (user + system) a process has used, s (NaN if it is gone)."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            fields = f.read().rsplit(')', 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
    except (OSError, IndexError, ValueError):
        return float('nan')


def _script(name):
    venv = pathlib.Path(sys.executable).parent.parent
    for p in (venv / 'lib' / 'ocr_nodes' / name, venv / 'bin' / name):
        if p.exists():
            return str(p)
    raise FileNotFoundError(name)


def usable_cores():
    """Return the number of CPUs this process may run on (``taskset`` narrows it)."""
    return len(os.sched_getaffinity(0))


def cpu_model():
    """Return the CPU model name (``bench.fit_batch``'s) and the number of usable CPUs."""
    from ocr_nodes.bench.fit_batch import _cpu_model
    return f'{_cpu_model()} x {usable_cores()}'


def resample_frames(frames, source_hz, rate_hz, count):
    """
    Frames of a recorded stream at another rate, joints linearly interpolated in time.

    Parameters
    ----------
    frames : list of ocr_msgs/Skeleton3D
        The recording, one frame per ``1 / source_hz`` s, same joints in every frame.
    source_hz, rate_hz : float
        Its rate and the rate wanted.
    count : int
        Frames wanted (the recording loops).

    Returns
    -------
    list of ocr_msgs/Skeleton3D
        New messages (the input is not modified).

    """
    from ocr_msgs.msg import Skeleton3D
    from rclpy.serialization import deserialize_message, serialize_message
    if rate_hz == source_hz:
        return [frames[k % len(frames)] for k in range(count)]
    raw = [serialize_message(m) for m in frames]
    out = []
    for k in range(count):
        x = k * source_hz / rate_hz
        i, w = int(x) % len(frames), x - int(x)
        j = (i + 1) % len(frames)
        m = deserialize_message(raw[i], Skeleton3D)
        b = frames[j]
        if w > 0.0 and list(b.joint_names) == list(m.joint_names):
            for p, q in zip(m.positions, b.positions):
                p.x, p.y, p.z = ((1 - w) * p.x + w * q.x, (1 - w) * p.y + w * q.y,
                                 (1 - w) * p.z + w * q.z)
        out.append(m)
    return out


def _percentiles(values):
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {'n': 0}
    return {'n': int(v.size), 'median_ms': float(np.median(v)),
            'p90_ms': float(np.percentile(v, 90)), 'p99_ms': float(np.percentile(v, 99))}


def run_benchmark(args):
    """Run the soak; print the figures; return them as a dict."""
    from diagnostic_msgs.msg import DiagnosticArray
    from ocr_msgs.msg import ModePosterior, Skeleton3D
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from rclpy.serialization import deserialize_message

    from ocr_nodes.core.files import bags
    from ocr_nodes.ros.conversions import seconds_to_stamp

    duration = float(getattr(args, 'duration', None) or (60.0 if args.quick else 600.0))
    particles = (args.particles or [50])[0]
    sample_s = float(getattr(args, 'sample_s', None) or 10.0)
    rate = float(args.rate or 30.0)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    env.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID')})
    bag = pathlib.Path(shipped_file('bags', 'demo_reach_30hz'))
    frames = [deserialize_message(raw, Skeleton3D)
              for _, _, _, raw in bags.iter_messages(bag, ['/skeleton'])]
    frames = resample_frames(frames, 30.0, rate, int(round(len(frames) * rate / 30.0)))
    n_bodies = int(getattr(args, 'bodies', None) or 2)
    bodies = [(str(b), b * len(frames) // n_bodies) for b in range(n_bodies)]
    per_body = bool(getattr(args, 'per_body', False))
    common = ['-p', f'particles:={particles}', '-p', f'seed:={args.seed}']
    if per_body:    # one namespaced process per body, sharing the input and output topics
        recognizers = {f'recognizer_{b}': [
            '-r', f'__ns:=/body{b}', '-r', 'skeleton:=/skeleton', '-r',
            'mode_posterior:=/mode_posterior', '-p', f'body_id:={b}', *common]
            for b, _ in bodies}
    else:
        recognizers = {'recognizer': common}
    procs = {'skeleton_ingest': subprocess.Popen([_script('skeleton_ingest')], env=env,
                                                 stdout=subprocess.DEVNULL,
                                                 stderr=subprocess.DEVNULL)}
    for name, ros_args in recognizers.items():
        procs[name] = subprocess.Popen([_script('recognizer'), '--ros-args', *ros_args],
                                       env=env, stdout=subprocess.DEVNULL,
                                       stderr=subprocess.DEVNULL)
    rclpy.init()
    node = rclpy.create_node('soak_driver')
    posts = []
    node.create_subscription(ModePosterior, 'mode_posterior',
                             lambda m: posts.append((time.monotonic(), m.body_id,
                                                     m.step_time_ms)), 1000)
    diags = {}      # body id -> key/values of its latest recognizer status

    def on_diagnostics(msg):
        for st in msg.status:
            if st.name == 'recognizer: frames':
                gates[st.hardware_id] = {v.key: v.value for v in st.values}
            if st.name.startswith('recognizer: body '):
                values = {v.key: v.value for v in st.values}
                values['level'] = int.from_bytes(st.level, 'little') if isinstance(
                    st.level, bytes) else int(st.level)
                diags[values.get('body_id', st.name).strip("'")] = values
                low = min(int(values['particles']), lowest.get(values['body_id'], 10 ** 9))
                lowest[values['body_id']] = low

    lowest, gates = {}, {}
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 100)
    pub = node.create_publisher(Skeleton3D, 'skeleton', qos_profile_sensor_data)
    samples, published = [], 0
    try:
        deadline = time.monotonic() + 120
        while (pub.get_subscription_count() < len(procs)
               or node.count_publishers('mode_posterior') < len(recognizers)) \
                and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        settle = time.monotonic() + 2.0      # discovery completes on both sides
        while time.monotonic() < settle:
            rclpy.spin_once(node, timeout_sec=0.05)
        t0 = time.monotonic()
        cpu0 = {n: cpu_seconds(p.pid) for n, p in procs.items()}
        stamp0 = node.get_clock().now().nanoseconds * 1e-9
        next_sample, k = t0, 0
        while time.monotonic() - t0 < duration:
            now = time.monotonic()
            if now >= next_sample:
                samples.append((now - t0, {n: rss_mb(p.pid) for n, p in procs.items()},
                                len(posts)))
                next_sample += sample_s
                if not getattr(args, 'json', False):
                    rs = samples[-1][1]
                    print(f'  t={now - t0:6.0f} s  RSS ' + '  '.join(
                        f'{n} {v:7.1f} MiB' for n, v in rs.items())
                        + f'  posteriors {len(posts)}', file=sys.stderr)
            # stamped at its due time, as a tracker stamps at capture: a late send (the
            # driver shares the cores) must not look like a burst of frames
            stamp = seconds_to_stamp(stamp0 + k / rate)
            for body, shift in bodies:
                msg = frames[(k + shift) % len(frames)]
                msg.header.stamp = stamp
                msg.body_id = body
                pub.publish(msg)
                published += 1
            k += 1
            due = t0 + k / rate
            while time.monotonic() < due:
                rclpy.spin_once(node, timeout_sec=max(0.0, due - time.monotonic()))
        end = time.monotonic() - t0
        cpu_share = {n: (cpu_seconds(p.pid) - cpu0[n]) / end for n, p in procs.items()}
        # let the recognizers drain their queues and report their counts once more
        drain = time.monotonic() + 20.0
        seen = len(diags)
        while time.monotonic() < drain:
            rclpy.spin_once(node, timeout_sec=0.1)
            pending = [int(v.get('frames_pending', 0)) for v in diags.values()]
            if len(diags) >= seen and pending and not any(pending) \
                    and time.monotonic() > t0 + end + 2.5:
                break
        alive = {n: p.poll() is None for n, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
        node.destroy_node()
        rclpy.try_shutdown()
    warm = [s for s in samples if s[0] >= min(60.0, duration / 3)]
    growth = {}
    for name in procs:
        if len(warm) >= 2:
            first, last = warm[0][1][name], max(s[1][name] for s in warm)
            growth[name] = 100.0 * (last - first) / first
    window = min(60.0, duration / 3)
    start_ms = [ms for t, _, ms in posts if t - posts[0][0] < window] if posts else []
    end_ms = [ms for t, _, ms in posts if t > posts[0][0] + end - window] if posts else []
    stepped = sum(int(v.get('frames_stepped', 0)) for v in diags.values())
    per_body = {b: {k: diags.get(b, {}).get(k) for k in (
        'frames_received', 'frames_stepped', 'frames_folded', 'frames_dropped',
        'observations_per_step', 'max_frames_per_step', 'particles', 'particle_reductions',
        'level')} for b, _ in bodies}
    for b in per_body:
        per_body[b]['fewest_particles'] = lowest.get(repr(b), lowest.get(b))
        # the /diagnostics figure is per period (0 once the stream stopped): from the totals
        steps = int(diags.get(b, {}).get('steps', 0) or 0)
        per_body[b]['observations_per_step'] = (
            f"{int(per_body[b]['frames_stepped'] or 0) / steps:.2f}" if steps else None)
    result = {
        'cpu': cpu_model(),
        'duration_s': end, 'rate_hz': rate, 'bodies': n_bodies, 'particles': particles,
        'frames_stepped': stepped, 'stepped_share': stepped / max(published, 1),
        'frames_dropped': sum(int(v.get('frames_dropped', 0)) for v in diags.values()),
        'recognizer_counts': per_body,
        'gate_counts': {h: {k: v for k, v in g.items() if k in (
            'frames', 'accepted', 'rejected', 'burst', 'stale_stamp', 'clock_jump')}
            for h, g in gates.items()},
        'recognizer_processes': len(recognizers),
        'published': published, 'posteriors': len(posts),
        'posteriors_per_body': {b: sum(1 for _, body, _ in posts if body == b)
                                for b, _ in bodies},
        'received_share': len(posts) / max(published, 1),
        'rss_mb': [{'t_s': t, **rs} for t, rs, _ in samples],
        'rss_growth_after_warmup_pct': growth,
        'step_ms_first_window': _percentiles(start_ms),
        'step_ms_last_window': _percentiles(end_ms),
        'nodes_alive_at_end': alive,
        'cpu_share_of_a_core': cpu_share,
        'load_average': os.getloadavg(),
    }
    if not getattr(args, 'json', False):
        print(f'soak on {result["cpu"]}: {end:.0f} s, {n_bodies} bodies at {rate:.0f} Hz, '
              f'{particles} particles, {len(recognizers)} recognizer process(es); '
              f'{stepped} of {published} frames stepped '
              f'({100 * result["stepped_share"]:.1f} %, {result["frames_dropped"]} dropped), '
              f'{len(posts)} posteriors ({100 * result["received_share"]:.0f} % of the '
              'frames had a step of their own, the others were folded)')
        for b, c in per_body.items():
            print(f'  body {b}: ' + ', '.join(f'{k} {v}' for k, v in c.items()))
        for h, g in result['gate_counts'].items():
            print(f'  {h} frames at its gate: ' + ', '.join(f'{k} {v}' for k, v in g.items()))
        for name, g in growth.items():
            print(f'  RSS growth after warm-up, {name}: {g:+.2f} %')
        for label, key in (('first', 'step_ms_first_window'), ('last', 'step_ms_last_window')):
            st = result[key]
            if st['n']:
                print(f'  step time, {label} {window:.0f} s: median {st["median_ms"]:.1f} ms, '
                      f'p90 {st["p90_ms"]:.1f} ms, p99 {st["p99_ms"]:.1f} ms (n = {st["n"]})')
        print('  CPU while streaming, share of one core: ' + ', '.join(
            f'{n} {100 * v:.0f} %' for n, v in cpu_share.items())
            + f' (all: {100 * sum(cpu_share.values()):.0f} % of one core, '
            f'{usable_cores()} usable)')
        print(f'  nodes alive at the end: {alive}; load average {result["load_average"]}')
    return result
