"""
PNG plots of the demo: posteriors over time, joint angles, weights on the cluster map.

Headless (matplotlib's Agg backend, :func:`ocr_nodes.core.files.figures.pyplot`). Works on
received messages (only their fields are read) so it plots exactly what went over DDS.
"""
import pathlib

import numpy as np
from ocr_nodes.core.files.figures import pyplot
from ocr_nodes.core.ocp.clusters import load_cluster_map


def _t(msg, t0):
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec - t0


def plot_posteriors(path, posts, stamp0, label_t, labels):
    """Posterior of each mode over time with the ground truth, like thesis Figs. 4.3-4.4."""
    plt = pyplot()
    modes = list(posts[0].modes)
    t = np.array([_t(p, stamp0) for p in posts])
    probs = np.array([p.probabilities for p in posts])
    fig, ax = plt.subplots(figsize=(10, 4))
    for k, m in enumerate(modes):
        ax.plot(t, probs[:, k], label=f'P({m})', lw=1.5)
    if labels:
        idx = np.array([modes.index(m) if m in modes else np.nan for m in labels])
        ax2 = ax.twinx()
        ax2.step(label_t, idx + 1, where='post', color='k', lw=2, label='true mode')
        ax2.set_ylim(0.5, len(modes) + 0.5)
        ax2.set_yticks(range(1, len(modes) + 1))
        ax2.set_ylabel('true mode')
    ax.set_xlabel('time (s)')
    ax.set_ylabel('posterior probability (eq. 4.11)')
    ax.set_ylim(-0.02, 1.08)
    ax.legend(loc='upper left', fontsize=8, ncol=len(modes))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_joint_angles(path, ingest_js, est_js, stamp0):
    """Joint angles from the track (ingest IK) against the filter's estimate (eq. 4.10)."""
    plt = pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    names = list(ingest_js[0].name) if ingest_js else [f'q{k}' for k in range(4)]
    for msgs, style, label in ((ingest_js, 'k-', 'track (IK)'), (est_js, 'r--', 'estimate')):
        if not msgs:
            continue
        t = np.array([_t(m, stamp0) for m in msgs])
        q = np.array([m.position for m in msgs])
        for k, ax in enumerate(axes):
            ax.plot(t, np.degrees(q[:, k]), style, lw=1.2, label=label)
    for k, ax in enumerate(axes):
        ax.set_ylabel(f'{names[k]} (deg)', fontsize=8)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel('time (s)')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_weights_on_map(path, fit, action='reach'):
    """Plot the fitted weights (and the library's) over the action's cluster map."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 5))
    loaded = load_cluster_map(action)
    if loaded is not None:
        wp, wv, labels = loaded
        ax.pcolormesh(wv, wp, labels.astype(float), shading='nearest', cmap='tab10',
                      alpha=0.6)
    if fit.get('success'):
        ax.plot(fit['log10_wv'], fit['log10_wp'], 'kx', ms=12, mew=3, label='estimate')
    ax.plot(fit['library_log10_wv'], fit['library_log10_wp'], 'o', mfc='none', mec='b',
            ms=12, mew=2, label='library primitive')
    ax.set_xlabel('log10 w_v')
    ax.set_ylabel('log10 w_p')
    ax.set_title(f"fit of {fit.get('segment_mode', '')}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def demo_plots(out, posts, track, label_t, labels, ingest_js, est_js, fit):
    """Write the demo's three PNGs into ``out``; return their paths."""
    out = pathlib.Path(out)
    stamp0 = float(track.stamps[0])
    label_t = np.asarray(label_t) - float(track.times[0])   # bag time -> stamp - stamp0
    paths = []
    if posts:
        paths.append(out / 'posteriors.png')
        plot_posteriors(paths[-1], posts, stamp0, label_t, labels)
    if ingest_js or est_js:
        paths.append(out / 'joint_angles.png')
        plot_joint_angles(paths[-1], ingest_js, est_js, stamp0)
    paths.append(out / 'weights_on_cluster_map.png')
    plot_weights_on_map(paths[-1], fit)
    return [str(p) for p in paths]
