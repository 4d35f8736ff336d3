"""
The one place that knows both ROS message types and core types.

Callbacks do: message -> conversion -> core -> message; everything numerical stays in
:mod:`ocr_nodes.core`.
"""
import math

from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PointStamped
import numpy as np
from ocr_msgs.msg import ModePosterior
from ocr_msgs.srv import FitCostWeights
from ocr_nodes.core.model.arm2d import lift_to_3d
from sensor_msgs.msg import JointState
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray


def serialized_body_id(raw):
    """
    Read ``body_id`` from a serialized ocr_msgs/Skeleton3D without deserializing it.

    A recognizer that runs one body skips the other bodies' frames so (deserializing one
    costs ~0.1-0.4 ms; at 4 bodies x 120 Hz that is most of a process's input work). The
    layout is CDR (XCDR1): a 4-byte encapsulation header, ``header.stamp`` (2 x 4 bytes),
    ``header.frame_id`` (uint32 length with the NUL, bytes), padding to 4, then ``body_id``
    alike; alignment counts from the end of the encapsulation header.

    Parameters
    ----------
    raw : bytes
        The serialized message.

    Returns
    -------
    str or None
        The id, or None when the bytes do not parse (then deserialize the message).

    """
    try:
        order = 'little' if raw[1] & 1 else 'big'
        n = int.from_bytes(raw[12:16], order)
        at = 12 + n
        at += -at % 4
        m = int.from_bytes(raw[4 + at:8 + at], order)
        if m < 1 or 8 + at + m > len(raw):
            return None
        return raw[8 + at:8 + at + m - 1].decode('utf-8', 'surrogatepass')
    except (IndexError, UnicodeDecodeError):
        return None


def stamp_to_seconds(stamp):
    """Return a builtin_interfaces/Time as float seconds."""
    return stamp.sec + 1e-9 * stamp.nanosec


def seconds_to_stamp(t):
    """Return float seconds as builtin_interfaces/Time (rounded to the nanosecond)."""
    sec = int(np.floor(t))
    carry, nanosec = divmod(int(round((t - sec) * 1e9)), 1_000_000_000)
    return Time(sec=sec + carry, nanosec=nanosec)


def skeleton_fields(msg):
    """Unpack a Skeleton3D into the arguments of :meth:`FrameGate.accept`."""
    return (msg.body_id, stamp_to_seconds(msg.header.stamp), msg.header.frame_id,
            list(msg.joint_names), [(p.x, p.y, p.z) for p in msg.positions],
            list(msg.confidences))


def skeleton_markers(msg):
    """
    Unpack a MarkerArray of skeleton joints into the input of :func:`group_markers`.

    Parameters
    ----------
    msg : visualization_msgs.msg.MarkerArray
        Skeleton joints, one marker each (Azure Kinect ROS driver style).

    Returns
    -------
    list of (marker_id, stamp_s, frame_id, (x, y, z))
        One entry per marker, in message order, for
        :func:`ocr_nodes.core.tracking.skeleton.group_markers`.

    """
    return [(m.id, stamp_to_seconds(m.header.stamp), m.header.frame_id,
             (m.pose.position.x, m.pose.position.y, m.pose.position.z))
            for m in msg.markers]


def point_to_array(p):
    """Return a geometry_msgs/Point as a (3,) array."""
    return np.array([p.x, p.y, p.z])


def array_to_point(a):
    """Return a 3-vector as geometry_msgs/Point."""
    return Point(x=float(a[0]), y=float(a[1]), z=float(a[2]))


def point_stamped(header, a):
    """Return a 3-vector as geometry_msgs/PointStamped with the given header."""
    return PointStamped(header=header, point=array_to_point(a))


def joint_state(header, names, q, qd=None, effort=None):
    """Build a sensor_msgs/JointState."""
    msg = JointState(header=header, name=list(names), position=[float(v) for v in q])
    if qd is not None:
        msg.velocity = [float(v) for v in qd]
    if effort is not None:
        msg.effort = [float(v) for v in effort]
    return msg


def mode_posterior(header, body_id, modes, result, particles):
    """Build an ocr_msgs/ModePosterior from a recognizer step result."""
    probs = np.asarray(result.probabilities, dtype=float)
    k = int(result.map_index)
    return ModePosterior(
        header=header, body_id=body_id, modes=list(modes),
        probabilities=[float(p) for p in probs], map_index=k, map_mode=modes[k],
        effective_sample_size=float(result.ess), particles=int(particles),
        log_likelihood=float(result.log_likelihood), step_time_ms=float(result.step_time_ms),
        exact_fallback_share=float(result.exact_fallback_share),
        prediction_only=bool(result.prediction_only), reinitialised=bool(result.reinitialised))


def posterior_markers(header, ns, primitives, result, to_frame=None, lifetime_s=0.0):
    """
    Build the RViz markers of one recognizer step.

    One sphere per primitive at its target, coloured by its posterior probability (red =
    probable, blue = improbable), and a line strip of the hand path predicted under the
    most probable mode (deleted when the step predicted none).

    Parameters
    ----------
    header : std_msgs.msg.Header
        Header of every marker: the input's stamp and frame (the tracker's
        ``header.frame_id``, which its TF tree has).
    ns : str
        Marker namespace, one per body (``ocr/<name>``), so that a DELETEALL in it
        (:func:`delete_markers`) removes that body's markers only.
    primitives : sequence of Primitive
        The library's primitives, in mode order; sphere ``k`` is at ``primitives[k].target``
        (planar (x, z) targets are lifted to (x, 0, z)).
    result : StepResult
        The recognizer step: ``probabilities`` (one per primitive) and
        ``predicted_hand_path`` (n x 3, m).
    to_frame : callable, optional
        Maps (n, 3) body-frame points (shoulder origin) to the header's frame, e.g.
        :meth:`ArmSample.to_tracker` of the body's latest sample; None keeps them as
        they are.
    lifetime_s : float
        Marker lifetime (s); 0 = until replaced or deleted.

    Returns
    -------
    visualization_msgs.msg.MarkerArray
        Spheres with ids 0..K-1, then the path with id 100.

    """
    def place(points):
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        return points if to_frame is None else np.asarray(to_frame(points)).reshape(-1, 3)

    lifetime = Duration(sec=int(lifetime_s), nanosec=int(round((lifetime_s % 1.0) * 1e9)))
    arr = MarkerArray()
    targets = place([lift_to_3d(prim.target) for prim in primitives])
    for k, target in enumerate(targets):
        m = Marker(header=header, ns=ns, id=k, type=Marker.SPHERE, action=Marker.ADD,
                   lifetime=lifetime)
        m.pose.position = array_to_point(target)
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = 0.06
        p = float(result.probabilities[k])
        m.color.r, m.color.g, m.color.b, m.color.a = p, 0.2, 1.0 - p, 0.4 + 0.6 * p
        arr.markers.append(m)
    path = Marker(header=header, ns=ns, id=100, type=Marker.LINE_STRIP, action=Marker.ADD,
                  lifetime=lifetime)
    path.pose.orientation.w = 1.0
    path.scale.x = 0.01
    path.color.g, path.color.a = 1.0, 1.0
    if len(result.predicted_hand_path):
        path.points = [array_to_point(p) for p in place(result.predicted_hand_path)]
    else:
        path.action = Marker.DELETE
    arr.markers.append(path)
    return arr


def delete_markers(header, ns):
    """
    Return a MarkerArray that deletes every marker of namespace ``ns`` (a body that left).

    Parameters
    ----------
    header : std_msgs.msg.Header
        Header of the DELETEALL marker.
    ns : str
        The body's marker namespace; RViz 2 (since Galactic) deletes only the markers of
        a DELETEALL's namespace when it is not empty.

    Returns
    -------
    visualization_msgs.msg.MarkerArray
        One marker, action DELETEALL.

    """
    return MarkerArray(markers=[Marker(header=header, ns=ns, id=0,
                                       action=Marker.DELETEALL)])


def fit_failure(message):
    """Return a FitCostWeights response that reports a refused/failed request."""
    res = FitCostWeights.Response(success=False, message=message, cluster=-1)
    res.log10_wp = res.log10_wv = float('nan')
    return res


def fit_result_to_response(result):
    """Convert a core FitResult into a FitCostWeights response."""
    r = result.residuals
    ml = result.extra.get('ml', {})
    cluster = -1 if result.cluster is None else int(result.cluster)
    return FitCostWeights.Response(
        success=bool(result.success), message=result.message,
        log10_wp=float(result.log10_wp), log10_wv=float(result.log10_wv),
        residual_state=float(r.get('state', math.nan)),
        residual_costate=float(r.get('costate', math.nan)),
        residual_control=float(r.get('control', math.nan)),
        residual_terminal=float(r.get('terminal', math.nan)),
        cluster=cluster, condition_number=float(result.condition_number),
        wp_identifiable=bool(result.wp_identifiable),
        wv_identifiable=bool(result.wv_identifiable), tf=float(result.tf),
        frames=int(result.frames), fit_ms=float(result.fit_ms),
        warnings=list(result.warnings),
        segment_start=float(result.segment.get('start_s', math.nan)),
        segment_end=float(result.segment.get('end_s', math.nan)),
        movements_found=len(result.movements),
        subject_height=float(result.subject.get('height_m', math.nan)),
        converged=bool(ml.get('converged', True)), solves=int(ml.get('solves', 0)))


def fit_row_to_response(row):
    """
    Convert a result dict of a batch fit into a FitCostWeights response.

    Parameters
    ----------
    row : dict
        One dict of :func:`ocr_nodes.core.ioc.batch.fit_row` (None where not computed).

    Returns
    -------
    FitCostWeights.Response

    """
    def num(key):
        value = row.get(key)
        return float('nan') if value is None else float(value)

    cluster = row.get('cluster')
    return FitCostWeights.Response(
        success=bool(row.get('success')), message=str(row.get('message') or ''),
        log10_wp=num('log10_wp'), log10_wv=num('log10_wv'),
        residual_state=num('residual_state'), residual_costate=num('residual_costate'),
        residual_control=num('residual_control'), residual_terminal=num('residual_terminal'),
        cluster=-1 if cluster is None else int(cluster),
        condition_number=num('condition_number'),
        wp_identifiable=bool(row.get('wp_identifiable')),
        wv_identifiable=bool(row.get('wv_identifiable')),
        tf=0.0 if row.get('tf') is None else float(row['tf']),
        frames=int(row.get('frames') or 0), fit_ms=num('fit_ms'),
        warnings=[w for w in str(row.get('warnings') or '').split('; ') if w],
        segment_start=num('segment_start'), segment_end=num('segment_end'),
        movements_found=int(row.get('movements') or 0), subject_height=num('model_height'),
        converged=True if row.get('converged') is None else bool(row['converged']),
        solves=int(row.get('solves') or 0))


#: /diagnostics levels by name
LEVELS = {'OK': DiagnosticStatus.OK, 'WARN': DiagnosticStatus.WARN,
          'ERROR': DiagnosticStatus.ERROR}


def diagnostic_status(node, name, values, level='OK', message=''):
    """
    Build one DiagnosticStatus of key/value figures.

    Parameters
    ----------
    node : rclpy.node.Node
        The reporting node (its fully qualified name is the hardware id).
    name : str
        Status name.
    values : dict
        Figures, written as key/value strings.
    level : {'OK', 'WARN', 'ERROR'}
        Severity.
    message : str
        One line saying what the level is for.

    Returns
    -------
    diagnostic_msgs.msg.DiagnosticStatus

    """
    return DiagnosticStatus(
        level=LEVELS[level], name=name, message=message,
        hardware_id=node.get_fully_qualified_name(),
        values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()])


def diagnostics(node, statuses):
    """
    Return a DiagnosticArray stamped now holding ``statuses``.

    Parameters
    ----------
    node : rclpy.node.Node
        The reporting node (its clock stamps the array).
    statuses : list of diagnostic_msgs.msg.DiagnosticStatus
        The statuses, e.g. from :func:`diagnostic_status`.

    Returns
    -------
    diagnostic_msgs.msg.DiagnosticArray

    """
    return DiagnosticArray(header=Header(stamp=node.get_clock().now().to_msg()),
                           status=list(statuses))
