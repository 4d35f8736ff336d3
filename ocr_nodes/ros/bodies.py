"""
Per-body bookkeeping of the nodes: topic names, publishers, and what /diagnostics says.

A body's topics live under ``humans/bodies/<name>/`` with ``<name> = topic_safe(body_id)``
(:func:`ocr_nodes.ros.params.topic_safe`); :class:`BodyTopics` creates a body's publishers
when it arrives, logs the id -> name mapping once, refuses a second live body on a name
that is taken, and destroys the publishers when the body leaves, so a node that saw
thousands of ids holds the topics of the bodies present only.
"""
from ocr_nodes.ros.params import printable_id, topic_safe
from rclpy.event_handler import PublisherEventCallbacks

#: a body whose share of rejected frames over the last period exceeds this is WARN
REJECTED_SHARE_WARN = 0.05


class BodyTopics:
    """
    The per-body publishers of one node.

    Parameters
    ----------
    node : rclpy.node.Node
        The node that owns the publishers.
    topics : sequence of (key, message type, topic suffix, QoS depth or profile)
        The publishers each body gets, e.g. ``('joint_states', JointState, 'joint_states',
        10)`` for ``humans/bodies/<name>/joint_states``.

    """

    def __init__(self, node, topics):
        self.node = node
        self.topics = tuple(topics)
        self.names = {}
        self.owners = {}
        self.pubs = {}

    def name(self, body_id):
        """Return the body's topic name component (whether or not it has publishers)."""
        return self.names.get(body_id) or topic_safe(body_id)

    def publishers(self, body_id):
        """
        Return the body's publishers by key, creating them on its first call.

        Parameters
        ----------
        body_id : str
            The tracker's body id.

        Returns
        -------
        dict or None
            key -> publisher; None when another live body holds the same name (then
            nothing is published for this one, and the refusal is logged).

        """
        pubs = self.pubs.get(body_id)
        if pubs is not None:
            return pubs
        name = topic_safe(body_id)
        owner = self.owners.get(name)
        if owner is not None and owner != body_id:
            self.node.get_logger().error(
                f'body {printable_id(body_id)} maps to humans/bodies/{name}/, which body '
                f'{printable_id(owner)} holds: not published', throttle_duration_sec=5.0)
            return None
        ns = f'humans/bodies/{name}'
        # no QoS event handlers: they are waitables, and a body's publishers are created
        # (by the recognizer's stepping thread) and destroyed at run time while the executor
        # may be building its wait set from the node's waitables
        pubs = {key: self.node.create_publisher(
            msg_type, f'{ns}/{suffix}', qos,
            event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))
            for key, msg_type, suffix, qos in self.topics}
        self.names[body_id], self.owners[name], self.pubs[body_id] = name, body_id, pubs
        self.node.get_logger().info(
            f'body {printable_id(body_id)} -> {ns}/ '
            f'({", ".join(suffix for _, _, suffix, _ in self.topics)})')
        return pubs

    def remove(self, body_id):
        """Destroy a body's publishers and free its name (the body left)."""
        pubs = self.pubs.pop(body_id, None)
        name = self.names.pop(body_id, None)
        if name is not None and self.owners.get(name) == body_id:
            del self.owners[name]
        for pub in (pubs or {}).values():
            self.node.destroy_publisher(pub)

    def __len__(self):
        """Return the number of bodies with publishers."""
        return len(self.pubs)


def rejected_share(counts):
    """
    Return the share of rejected frames in a period's counts (0 without frames).

    Parameters
    ----------
    counts : mapping
        ``frames`` and ``rejected`` counts (:meth:`FrameGate.take_period`).

    Returns
    -------
    float

    """
    frames = counts.get('frames', 0)
    return counts.get('rejected', 0) / frames if frames else 0.0


def frames_verdict(counts, period_s):
    """
    Level and message of a period's frame counts: WARN above 5 % rejected.

    Parameters
    ----------
    counts : mapping
        The period's ``frames``, ``rejected`` and rejection reasons.
    period_s : float
        Length of the period (s), for the message.

    Returns
    -------
    (str, str)
        'OK' or 'WARN', and a line with the counts (the most frequent reasons first).

    """
    share = rejected_share(counts)
    text = (f"{counts.get('rejected', 0)} of {counts.get('frames', 0)} frames rejected "
            f'({100 * share:.1f} %) in the last {period_s:g} s')
    reasons = sorted(((n, k) for k, n in counts.items()
                      if k not in ('frames', 'accepted', 'rejected', 'restarts') and n),
                     reverse=True)
    if reasons:
        text += ': ' + ', '.join(f'{k} {n}' for n, k in reasons[:4])
    return ('WARN' if share > REJECTED_SHARE_WARN else 'OK'), text


def worst(*levels):
    """Return the most severe of 'OK', 'WARN', 'ERROR'."""
    order = ('OK', 'WARN', 'ERROR')
    return max(levels, key=order.index)
