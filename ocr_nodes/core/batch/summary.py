"""
Summary of a batch fit: the weights per subject and label, and their scatter over the map.

:func:`summarize` groups the successful fits of a results table by action, subject and
label and gives the median and the interquartile range (IQR, the 25th to 75th percentile
spread) of log10 w_p and log10 w_v, and how many fits fell in each cluster: the numbers of
the thesis's Tables 3.4/3.5. :func:`plot_summary` draws the estimates as red crosses over the
action's cluster map (the shipped map of ``ocr sweep``, its cells marked per cluster), one
panel per subject and one for all subjects, a row of panels per action and label: thesis
Figs. 3.14-3.18.
"""
import numpy as np
from ocr_nodes.core.files.figures import pyplot
from ocr_nodes.core.ocp.clusters import ClusterMapError, load_cluster_map

#: most subjects drawn in panels of their own in a row of :func:`plot_summary` (beyond it,
#: only the panel of all subjects)
MAX_SUBJECT_PANELS = 7


def _group_key(row):
    return (row.get('action') or '', row.get('subject') or '', row.get('label') or '')


def _finite(values):
    a = np.asarray([v for v in values if v is not None], dtype=float)
    return a[np.isfinite(a)]


def _median_iqr(values):
    a = _finite(values)
    if a.size == 0:
        return None, None
    q25, q50, q75 = np.percentile(a, [25.0, 50.0, 75.0])
    return float(q50), float(q75 - q25)


def summarize(rows):
    """
    Median and spread of the weights per action, subject and label.

    Parameters
    ----------
    rows : list of dict
        Result rows (``action``, ``subject``, ``label``, ``success``, ``log10_wp``,
        ``log10_wv``, ``cluster``).

    Returns
    -------
    list of dict
        One per (action, subject, label), sorted: ``action``, ``subject``, ``label`` (''
        where the manifest gave none), ``fits`` (result rows), ``ok`` (successful),
        ``median_log10_wp``, ``iqr_log10_wp``, ``median_log10_wv``, ``iqr_log10_wv`` (of
        the successful fits; None without any) and ``clusters`` ({cluster: count}).

    """
    groups = {}
    for row in rows:
        groups.setdefault(_group_key(row), []).append(row)
    out = []
    for (action, subject, label), members in sorted(groups.items()):
        ok = [r for r in members if r.get('success')]
        wp = _median_iqr(r.get('log10_wp') for r in ok)
        wv = _median_iqr(r.get('log10_wv') for r in ok)
        clusters = {}
        for r in ok:
            if r.get('cluster') is not None:
                clusters[int(r['cluster'])] = clusters.get(int(r['cluster']), 0) + 1
        out.append({'action': action, 'subject': subject, 'label': label,
                    'fits': len(members), 'ok': len(ok),
                    'median_log10_wp': wp[0], 'iqr_log10_wp': wp[1],
                    'median_log10_wv': wv[0], 'iqr_log10_wv': wv[1],
                    'clusters': dict(sorted(clusters.items()))})
    return out


def format_summary(groups):
    """
    Format the summary as a text table.

    Parameters
    ----------
    groups : list of dict
        :func:`summarize`.

    Returns
    -------
    str
        One line per group: fits, successful, median (IQR) of log10 w_p and log10 w_v,
        clusters as ``cluster:count``.

    """
    def num(v):
        return '-' if v is None else f'{v:.2f}'

    head = (f'{"action":<6} {"subject":<12} {"label":<12} {"fits":>5} {"ok":>4}  '
            f'{"log10 w_p median (IQR)":>23}  {"log10 w_v median (IQR)":>23}  clusters')
    lines = [head]
    for g in groups:
        wp = f'{num(g["median_log10_wp"])} ({num(g["iqr_log10_wp"])})'
        wv = f'{num(g["median_log10_wv"])} ({num(g["iqr_log10_wv"])})'
        clusters = ' '.join(f'{c}:{n}' for c, n in g['clusters'].items()) or '-'
        lines.append(f'{g["action"]:<6} {g["subject"] or "-":<12} {g["label"] or "-":<12} '
                     f'{g["fits"]:>5} {g["ok"]:>4}  {wp:>23}  {wv:>23}  {clusters}')
    return '\n'.join(lines)


def _draw_map(ax, loaded, colours):
    markers = 'osD^vP*Xh<>p'
    if loaded is None:
        return
    log_wp, log_wv, labels = loaded
    for c in sorted(set(labels.ravel().tolist()) - {-1}):
        ii, jj = np.nonzero(labels == c)
        ax.scatter(log_wp[ii], log_wv[jj], marker=markers[c % len(markers)],
                   facecolors='none', edgecolors=colours(c % 10), s=34, lw=0.9,
                   label=f'cluster {c}')


def plot_summary(rows, path):
    """
    Draw the estimates over the cluster map (thesis Figs. 3.14-3.18) to a PNG.

    Parameters
    ----------
    rows : list of dict
        Result rows; the successful fits are drawn.
    path : str or os.PathLike
        Output PNG.

    Returns
    -------
    int
        Number of estimates drawn.

    """
    plt = pyplot()
    ok = [r for r in rows if r.get('success') and r.get('log10_wp') is not None
          and r.get('log10_wv') is not None]
    blocks = {}
    for r in ok:
        blocks.setdefault((r.get('action') or '', r.get('label') or ''), []).append(r)
    if not blocks:
        blocks[('', '')] = []
    layout = []
    for (action, label), members in sorted(blocks.items()):
        subjects = sorted({r.get('subject') or '' for r in members})
        panels = ([(s, [r for r in members if (r.get('subject') or '') == s])
                   for s in subjects] if 1 < len(subjects) <= MAX_SUBJECT_PANELS else [])
        layout.append((action, label, panels + [('all subjects', members)]))
    ncols = max(len(p) for _, _, p in layout)
    fig, axes = plt.subplots(len(layout), ncols, figsize=(3.6 * ncols, 3.5 * len(layout)),
                             squeeze=False)
    colours = plt.get_cmap('tab10')
    drawn = 0
    for i, (action, label, panels) in enumerate(layout):
        try:
            loaded = load_cluster_map(action) if action else None
        except ClusterMapError:
            loaded = None
        for j in range(ncols):
            ax = axes[i][j]
            if j >= len(panels):
                ax.axis('off')
                continue
            name, members = panels[j]
            _draw_map(ax, loaded, colours)
            wp = [r['log10_wp'] for r in members]
            wv = [r['log10_wv'] for r in members]
            ax.plot(wp, wv, 'x', color='red', ms=7, mew=1.8, label='estimates')
            drawn += len(members) if name == 'all subjects' else 0
            title = ' / '.join(v for v in (action, label, name or 'no subject') if v)
            ax.set_title(f'{title} ({len(members)})', fontsize=8)
            ax.set_xlabel('log10 w_p', fontsize=8)
            ax.set_ylabel('log10 w_v', fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        if loaded is not None or panels[-1][1]:
            axes[i][len(panels) - 1].legend(fontsize=6, loc='upper left',
                                            bbox_to_anchor=(1.0, 1.0), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return drawn
