"""
``make demo``: the whole pipeline on a bundled bag, as a user would run it.

Starts ``skeleton_ingest``, ``recognizer`` and ``estimator`` as separate processes exactly
as ``ros2 run`` starts them (the installed console scripts), replays the bag at its recorded
rate with ``bag_player``, shows the posterior of each mode live in the terminal, then calls
``fit_cost_weights`` on the first segment, prints the weights, writes PNG plots and a JSON
summary to ``out/`` and shuts everything down.

    python -m ocr_nodes.ros.demo [--bag bags/demo_reach_7hz] [--particles 200] [--out out]
"""
import argparse
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
from ocr_nodes.core.files.resources import shipped_file, SOURCE_ROOT


def script(name):
    """Return the installed console script ``name`` (where ``ros2 run`` looks)."""
    venv = pathlib.Path(sys.executable).parent.parent
    for p in (venv / 'lib' / 'ocr_nodes' / name, venv / 'bin' / name):
        if p.exists():
            return str(p)
    raise SystemExit(f'demo: console script {name} not installed; run make setup')


def parse_args(argv):
    """Parse the demo's options."""
    p = argparse.ArgumentParser(prog='ocr-demo', description=__doc__.strip().splitlines()[0])
    p.add_argument('--bag', default=shipped_file('bags', 'demo_reach_7hz'))
    p.add_argument('--particles', type=int, default=200)
    p.add_argument('--rate', type=float, default=1.0, help='playback speed factor')
    p.add_argument('--out', default=str(SOURCE_ROOT / 'out'))
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS domain (default: derived from the process id)')
    p.add_argument('--no-live', action='store_true', help='no live terminal bars')
    return p.parse_args(argv)


class Processes:
    """The node processes of the demo; stopped with SIGINT (as Ctrl-C would), then killed."""

    def __init__(self, env, log_dir):
        self.env, self.log_dir, self.procs = env, log_dir, {}

    def start(self, name, args):
        """Start one executable with its output logged to out/logs/<name>.log."""
        log = open(self.log_dir / f'{name}.log', 'w')
        self.procs[name] = (subprocess.Popen([script(name), *args], env=self.env,
                                             stdout=log, stderr=subprocess.STDOUT), log)

    def alive(self):
        """Return the names of processes that have not exited."""
        return [n for n, (p, _) in self.procs.items() if p.poll() is None]

    def stop(self):
        """Stop every process cleanly; return their exit codes."""
        for p, _ in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        codes = {}
        for name, (p, log) in self.procs.items():
            try:
                codes[name] = p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
            log.close()
        return codes


def bars(modes, probs, truth, width=18):
    """Render one terminal line of per-mode posterior bars."""
    cells = []
    for m, p in zip(modes, probs):
        n = int(round(p * width))
        mark = '*' if m == truth else ' '
        cells.append(f'{mark}{m[:16]:>16} {"#" * n}{"." * (width - n)} {p:4.2f}')
    return ' | '.join(cells)


def segments(times, labels):
    """Return [(mode, t_start, t_end)] of constant-label runs."""
    out, start = [], 0
    for k in range(1, len(labels) + 1):
        if k == len(labels) or labels[k] != labels[start]:
            out.append((labels[start], float(times[start]), float(times[k - 1])))
            start = k
    return out


def run(args):
    """Run the demo; return the process exit code."""
    from ocr_msgs.msg import ModeLabel, ModePosterior
    from ocr_msgs.srv import FitCostWeights
    import rclpy
    from sensor_msgs.msg import JointState

    from ocr_nodes.core.files import bags
    from ocr_nodes.core.recognition.primitives import default_library_path, load_library
    from ocr_nodes.core.recognition.recognizer import RecognizerConfig

    bag = pathlib.Path(args.bag).resolve()
    if not bag.exists():
        print(f'demo: bag {bag} not found', file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)
    (out / 'logs').mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()
    track = bags.read_skeleton_bag(bag)
    label_t, labels = bags.read_labels(bag)
    library = load_library(default_library_path())
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1',
               ROS_DOMAIN_ID=str(args.domain_id if args.domain_id is not None
                                 else 101 - os.getpid() % 50))
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID')})
    rest = ' and rest' if RecognizerConfig.rest_mode else ''
    print(f'demo: {bag.name}: {len(track)} frames, {track.times[-1]:.1f} s, modes '
          f'{list(library.mode_names)}{rest}; ROS_DOMAIN_ID={env["ROS_DOMAIN_ID"]} '
          '(loopback only)')
    procs = Processes(env, out / 'logs')
    procs.start('skeleton_ingest', ['--ros-args', '-p', 'diagnostics_period:=1.0'])
    procs.start('recognizer', ['--ros-args', '-p', f'particles:={args.particles}',
                               '-p', 'input_reliable:=true', '-p', 'input_queue_depth:=5000'])
    procs.start('estimator', ['--ros-args', '-p', f'bag_root:={bag.parent}',
                              '-p', 'build_cluster_maps:=true'])
    rclpy.init()
    node = rclpy.create_node('ocr_demo')
    posts, truth, ingest_js, est_js = [], [], [], []
    node.create_subscription(ModePosterior, 'mode_posterior', posts.append, 5000)
    node.create_subscription(ModeLabel, '/skeleton/ground_truth', truth.append, 5000)
    body = track.body_id
    from ocr_nodes.ros.conversions import stamp_to_seconds
    from ocr_nodes.ros.params import topic_safe
    ns = f'humans/bodies/{topic_safe(body)}'
    node.create_subscription(JointState, f'{ns}/joint_states', ingest_js.append, 5000)
    node.create_subscription(JointState, f'{ns}/estimated_joint_states', est_js.append, 5000)
    client = node.create_client(FitCostWeights, 'fit_cost_weights')
    summary = {'bag': str(bag), 'frames': len(track), 'particles': args.particles}
    code = 0
    try:
        deadline = time.monotonic() + 120
        print('demo: waiting for the nodes (the recognizer builds its solvers once) ...')
        while time.monotonic() < deadline and (
                node.count_subscribers('/skeleton') < 2
                or node.count_publishers('mode_posterior') < 1
                or not client.service_is_ready()):
            rclpy.spin_once(node, timeout_sec=0.1)
            if len(procs.alive()) < 3:
                raise RuntimeError(f'a node exited early; see {out / "logs"}')
        if time.monotonic() >= deadline:
            raise RuntimeError('nodes did not come up within 120 s')
        time.sleep(0.5)
        # the ingest node and the recognizer both read /skeleton: play when both are matched
        # (a reliable, volatile publisher keeps nothing for a reader matched later)
        # recorded stamps (--no-restamp): the accuracy matches posteriors to the bag's frames
        procs.start('bag_player', [str(bag), '--rate', str(args.rate), '--no-restamp',
                                   '--wait-for-subscribers', '/skeleton=2'])
        t_play = time.monotonic()
        last_line = 0.0
        deadline = t_play + track.times[-1] / args.rate + 90
        last_post, n_seen = time.monotonic(), 0
        last_stamp = round(float(track.stamps[-1]), 6)
        while (not posts or round(stamp_to_seconds(posts[-1].header.stamp), 6) != last_stamp) \
                and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
            if len(posts) != n_seen:
                last_post, n_seen = time.monotonic(), len(posts)
            elif 'bag_player' not in procs.alive() and time.monotonic() - last_post > 10.0:
                break   # the bag is played and nothing came for 10 s: frames were lost
            if not args.no_live and posts and time.monotonic() - last_line > 0.1:
                p = posts[-1]
                gt = truth[min(len(posts), len(truth)) - 1].mode if truth else ''
                sys.stdout.write('\r' + bars(list(p.modes), list(p.probabilities), gt) + ' ')
                sys.stdout.flush()
                last_line = time.monotonic()
        print()
        t_done = time.monotonic()
        print(f'demo: {len(posts)} posteriors for {len(track)} frames in '
              f'{t_done - t_play:.1f} s (bag lasts {track.times[-1] / args.rate:.1f} s)')
        summary.update(recognition_summary(posts, track, label_t, labels, library))
        print(f"demo: frame accuracy {summary['accuracy']:.3f} "
              f"(median step {summary['step_ms_median']:.1f} ms)")
        segs = segments(label_t, labels)
        mode, s0, s1 = segs[0]
        target = library.primitives[library.index(mode)].target_array
        req = FitCostWeights.Request(bag_path=bag.name, action='reach',
                                     start_time=float(s0), end_time=float(s1))
        req.target.x, req.target.y, req.target.z = (float(v) for v in target)
        future = client.call_async(req)
        rclpy.spin_until_future_complete(node, future, timeout_sec=60)
        res = future.result()
        prim = library.primitives[library.index(mode)]
        summary['fit'] = fit_summary(res, mode, s0, s1, prim)
        f = summary['fit']
        if res is None:
            print('demo: the estimator did not answer within 60 s')
            code = 1
        elif res.segment_end > res.segment_start:
            print(f'demo: fit of the movement {res.segment_start:.2f}-{res.segment_end:.2f} s '
                  f'({res.frames} frames) found in the segment of {mode} [{s0:.2f}, '
                  f"{s1:.2f}] s: log10 w_p = {f['log10_wp']:.2f}, log10 w_v = "
                  f"{f['log10_wv']:.2f} (library: {f['library_log10_wp']:.2f}, "
                  f"{f['library_log10_wv']:.2f}), cluster {f['cluster']}, "
                  f"{f['fit_ms']:.0f} ms")
            # an honest 'not determined' is an answer: the demo shows it, it does not fail
            print(f"demo: the estimator says: {'success' if res.success else 'no success'}; "
                  f'{res.message}')
        else:
            print(f'demo: the estimator refused the request: {res.message}')
            code = 1
        from ocr_nodes.ros import plots
        summary['plots'] = plots.demo_plots(out, posts, track, label_t, labels, ingest_js,
                                            est_js, summary['fit'])
    except RuntimeError as exc:
        print(f'\ndemo: {exc}', file=sys.stderr)
        code = 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        summary['exit_codes'] = procs.stop()
    summary['wall_s'] = time.monotonic() - t_start
    (out / 'summary.json').write_text(json.dumps(summary, indent=2, default=float))
    print(f"demo: wrote {out / 'summary.json'} and plots in {out}; "
          f"{summary['wall_s']:.0f} s in all; nodes exited with {summary['exit_codes']}")
    return code


def recognition_summary(posts, track, label_t, labels, library):
    """Frame accuracy of the received posteriors against the bag's ground truth."""
    from ocr_nodes.ros.conversions import stamp_to_seconds
    names = list(library.mode_names)
    stamp_of = {round(float(s), 6): k for k, s in enumerate(track.stamps)}
    pred = np.full(len(track), -1)
    for p in posts:
        k = stamp_of.get(round(stamp_to_seconds(p.header.stamp), 6))
        if k is not None:
            pred[k] = p.map_index
    # a step that folded frames which waited is stamped with its last frame: the frames
    # before it, back to the previous posterior, are in its likelihood and take its MAP;
    # frames after the last posterior stay unanswered (-1, counted wrong)
    for k in range(len(pred) - 2, -1, -1):
        if pred[k] < 0:
            pred[k] = pred[k + 1]
    truth = np.array([names.index(m) if m in names else -1 for m in labels])
    n = min(len(truth), len(pred))
    ok = (pred[:n] == truth[:n]) & (truth[:n] >= 0)
    ms = np.array([p.step_time_ms for p in posts]) if posts else np.zeros(1)
    return {'accuracy': float(ok.mean()) if n else float('nan'),
            'posteriors': len(posts), 'step_ms_median': float(np.median(ms)),
            'step_ms_p99': float(np.percentile(ms, 99))}


def fit_summary(res, mode, s0, s1, prim):
    """Summarise a FitCostWeights response for the JSON file."""
    base = {'segment_mode': mode, 'start_time': s0, 'end_time': s1,
            'library_log10_wp': float(np.log10(prim.w_p)),
            'library_log10_wv': float(np.log10(prim.w_v))}
    if res is None:
        return dict(base, success=False, message='no answer from the estimator')
    return dict(base, success=res.success, message=res.message, log10_wp=res.log10_wp,
                log10_wv=res.log10_wv, cluster=res.cluster, fit_ms=res.fit_ms,
                residuals={'state': res.residual_state, 'costate': res.residual_costate,
                           'control': res.residual_control,
                           'terminal': res.residual_terminal},
                condition_number=res.condition_number, tf=res.tf, frames=res.frames,
                segment_start=res.segment_start, segment_end=res.segment_end,
                warnings=list(res.warnings), converged=res.converged)


def main(argv=None):
    """Entry point: ``python -m ocr_nodes.ros.demo``."""
    return run(parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == '__main__':
    sys.exit(main())
