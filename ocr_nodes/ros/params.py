"""
Node configuration shared by the nodes: parameter declaration, input QoS, topic names.

Every parameter is declared with a descriptor that states its unit and, for numbers, its
range (``FloatingPointRange``/``IntegerRange``, which rclpy enforces on every set); a
:class:`NodeParameters` holds a node's declarations, checks the values it starts with
(a bad one is a ``ValueError``, which :func:`ocr_nodes.ros.runner.spin` turns into exit
status 2 with the reason) and, once started, checks every change at run time
(on-set-parameters callback) and applies it (post-set callback); parameters whose change
cannot apply are read-only. The tracker input's QoS is itself configured by parameters;
per-body topics are named from the body id by :func:`topic_safe`.
"""
import hashlib
import math
import re

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.exceptions import ParameterException
from rclpy.qos import HistoryPolicy, qos_profile_sensor_data, QoSProfile, ReliabilityPolicy

#: longest body id used as its own topic name component (longer ids are hashed)
MAX_PLAIN_ID_LENGTH = 32
#: characters of the readable prefix kept in a hashed name
HASHED_PREFIX_LENGTH = 16
#: hexadecimal digits of the SHA-256 of the id in a hashed name (48 bits)
HASH_DIGITS = 12
#: longest name :func:`topic_safe` returns
MAX_NAME_LENGTH = max(MAX_PLAIN_ID_LENGTH, HASHED_PREFIX_LENGTH + 1 + HASH_DIGITS)

_PLAIN = re.compile(r'[A-Za-z][A-Za-z0-9]*\Z')
_DIGITS_FIRST = re.compile(r'[0-9][A-Za-z0-9]*\Z')
_B_DIGIT = re.compile(r'b[0-9]')


def topic_safe(body_id):
    """
    Return the topic name component of a body id: topic-safe, injective, length-bounded.

    Three disjoint cases, so no two ids share a name:

    * letters and digits only, starting with a letter, at most 32 characters, and not
      ``b`` followed by a digit: the id itself (``alice``, ``Body2``);
    * letters and digits only, starting with a digit, at most 31 characters: ``b`` in
      front (``0`` -> ``b0``, ``7a`` -> ``b7a``); these are the only names that are ``b``
      followed by a digit and contain no ``_``;
    * anything else (empty, other characters, longer, or an id like ``b7`` itself): up to
      16 letters and digits of the id (runs of other characters become one ``_``), then
      ``_`` and the first 12 hexadecimal digits of the SHA-256 of its UTF-8 bytes
      (``a/b`` -> ``a_b_c14cddc033f6``, ``""`` -> ``b_e3b0c44298fc``); always contains
      ``_``, never ``__``.

    Names are at most 32 characters. Distinct ids in the third case share a name only if
    their hashes share 48 bits (the nodes also refuse a second live body on a name taken).

    Parameters
    ----------
    body_id : str
        The tracker's body id (any characters, any length).

    Returns
    -------
    str
        The name, valid as one token of a ROS topic name.

    """
    body_id = str(body_id)
    if (len(body_id) <= MAX_PLAIN_ID_LENGTH and _PLAIN.match(body_id)
            and not _B_DIGIT.match(body_id)):
        return body_id
    if len(body_id) < MAX_PLAIN_ID_LENGTH and _DIGITS_FIRST.match(body_id):
        return 'b' + body_id
    digest = hashlib.sha256(body_id.encode('utf-8', 'surrogatepass')).hexdigest()
    prefix = re.sub(r'[^A-Za-z0-9]+', '_', body_id[:4 * HASHED_PREFIX_LENGTH]).strip('_')
    prefix = prefix[:HASHED_PREFIX_LENGTH].rstrip('_')
    if not prefix or not prefix[0].isalpha():
        prefix = ('b' + prefix)[:HASHED_PREFIX_LENGTH].rstrip('_')
    return f'{prefix}_{digest[:HASH_DIGITS]}'


def printable_id(body_id, limit=40):
    """
    Return a body id for log lines: its repr, shortened to ``limit`` characters.

    Parameters
    ----------
    body_id : str
        The id (any length, any characters).
    limit : int
        Longest text returned before the length note.

    Returns
    -------
    str
        ``repr(body_id)``, or its first ``limit`` characters, ``...`` and the length.

    """
    text = repr(str(body_id))
    if len(text) <= limit:
        return text
    return f'{text[:limit]}... ({len(str(body_id))} characters)'


def _range_text(low, high):
    return f'[{low:g}, {high:g}]'


def zero_or_at_least(low, unit, zero_means='the library default'):
    """
    Return a ``check`` for :meth:`NodeParameters.declare`: 0 (a default) or at least ``low``.

    Parameters
    ----------
    low : float
        Smallest non-zero value.
    unit : str
        Its unit, for the message.
    zero_means : str
        What 0 stands for, for the message.

    Returns
    -------
    callable
        ``check(value) -> str or None``.

    """
    def check(value):
        if value != 0.0 and value < low:
            return f'must be 0 ({zero_means}) or at least {low:g} {unit}'
        return None
    return check


class NodeParameters:
    """
    The declared parameters of one node, their checks and how a change applies.

    Parameters
    ----------
    node : rclpy.node.Node
        The node the parameters are declared on.

    Notes
    -----
    Declare every parameter with :meth:`declare`, build the node, then call :meth:`start`:
    it checks the values the node starts with (``ValueError`` naming the first bad one)
    and from then on rejects a bad value set at run time with the reason and applies a
    good one through the parameter's ``apply`` callable.

    """

    def __init__(self, node):
        self.node = node
        self.specs = {}

    def declare(self, name, default, description, low=None, high=None, choices=None,
                check=None, apply=None, read_only=False, any_type=False):
        """
        Declare one parameter with a descriptor and return its value.

        Parameters
        ----------
        name : str
            Parameter name.
        default
            Default value; its type fixes the parameter's type.
        description : str
            What it is, with its unit.
        low, high : float or int, optional
            Inclusive range of a number, put in the descriptor (``FloatingPointRange`` for
            a float default, ``IntegerRange`` for an int); rclpy refuses values outside it.
        choices : sequence of str, optional
            The values a string parameter may take.
        check : callable, optional
            ``check(value) -> str or None``: a reason the value is refused, or None.
        apply : callable, optional
            ``apply(value)``: makes a run-time change take effect; required unless
            ``read_only``.
        read_only : bool
            Whether it is fixed after start-up (its change cannot apply).
        any_type : bool
            Accept a value of any type (e.g. ``-p body_id:=0``, an integer on the command
            line, for a string parameter); the caller converts it.

        Returns
        -------
        object
            The parameter's value (the override given at start-up, or the default).

        Raises
        ------
        ValueError
            When the start-up value has the wrong type or lies outside the range.

        """
        if not read_only and apply is None:
            raise TypeError(f'parameter {name}: a dynamic parameter needs apply()')
        desc = ParameterDescriptor(description=description, read_only=read_only,
                                   dynamic_typing=bool(any_type))
        constraints = []
        if low is not None or high is not None:
            if isinstance(default, bool) or not isinstance(default, (int, float)):
                raise TypeError(f'parameter {name}: a range needs a number')
            if isinstance(default, int):
                desc.integer_range = [IntegerRange(from_value=int(low), to_value=int(high),
                                                   step=1)]
            else:
                desc.floating_point_range = [FloatingPointRange(
                    from_value=float(low), to_value=float(high), step=0.0)]
            constraints.append('range ' + _range_text(low, high))
        if choices:
            constraints.append('one of ' + ', '.join(map(str, choices)))
        if read_only:
            constraints.append('read-only (fixed at start-up)')
        desc.additional_constraints = '; '.join(constraints)
        try:
            value = self.node.declare_parameter(name, default, desc).value
        except ParameterException as exc:
            where = f' (range {_range_text(low, high)})' if low is not None else ''
            raise ValueError(f'parameter {name}{where}: {exc.args[0]}') from None
        self.specs[name] = {'check': check, 'apply': apply, 'choices': choices,
                            'low': low, 'high': high}
        return value

    def refusal(self, name, value):
        """
        Return why ``value`` is refused for parameter ``name``, or None when it is good.

        Parameters
        ----------
        name : str
            A parameter declared with :meth:`declare`.
        value
            The value to check (its type and range are rclpy's to check).

        Returns
        -------
        str or None
            The reason, naming the parameter and the value.

        """
        spec = self.specs.get(name)
        if spec is None:
            return None
        if isinstance(value, float) and not math.isfinite(value):
            return f'parameter {name} = {value!r} is not a finite number'
        if spec['choices'] and value not in spec['choices']:
            return (f'parameter {name} = {value!r} is not one of '
                    + ', '.join(repr(c) for c in spec['choices']))
        if spec['check'] is not None:
            why = spec['check'](value)
            if why:
                return f'parameter {name} = {value!r}: {why}'
        return None

    def start(self):
        """
        Check every start-up value and register the run-time check and apply callbacks.

        Raises
        ------
        ValueError
            With the reason, for the first parameter whose start-up value is refused.

        """
        for name in self.specs:
            why = self.refusal(name, self.node.get_parameter(name).value)
            if why:
                raise ValueError(why)
        self.node.add_on_set_parameters_callback(self._on_set)
        self.node.add_post_set_parameters_callback(self._post_set)

    def _on_set(self, parameters):
        for p in parameters:
            why = self.refusal(p.name, p.value)
            if why:
                self.node.get_logger().warning(f'refused: {why}')
                return SetParametersResult(successful=False, reason=why)
        return SetParametersResult(successful=True)

    def _post_set(self, parameters):
        for p in parameters:
            spec = self.specs.get(p.name)
            if spec is None or spec['apply'] is None:
                continue
            try:
                spec['apply'](p.value)
            except Exception as exc:  # a failed apply must not take the node down
                self.node.get_logger().error(f'parameter {p.name} = {p.value!r} could not '
                                             f'be applied: {exc!r}')
            else:
                self.node.get_logger().info(f'parameter {p.name} = {p.value!r} applied')


#: the recognizer's default input depth: 0.8 s of a 120 Hz body or of 4 bodies at 30 Hz
#: (its steps fold what waited; the sensor-data depth of 5 lost frames to DDS at 120 Hz,
#: and a process of a loaded host can stand still for a few tenths of a second)
RECOGNIZER_INPUT_QUEUE_DEPTH = 100


def input_qos(params, depth=qos_profile_sensor_data.depth):
    """
    Declare the input QoS parameters and return the QoS of the tracker input.

    Sensor-data QoS (best effort, depth 5 unless ``depth`` says otherwise) for live streams;
    ``input_reliable`` with a large ``input_queue_depth`` replays bags without loss. Both
    are read-only: the subscription's QoS is fixed when it is created.

    Parameters
    ----------
    params : NodeParameters
        The node's parameters; ``input_queue_depth`` and ``input_reliable`` are declared.
    depth : int
        Default of ``input_queue_depth``.

    Returns
    -------
    rclpy.qos.QoSProfile
        ``qos_profile_sensor_data`` itself when the parameters keep its values, otherwise
        a keep-last profile of that depth, reliable or best effort.

    """
    depth = params.declare('input_queue_depth', int(depth),
                           'skeleton subscription depth (large + input_reliable for replay)',
                           low=1, high=100000, read_only=True)
    reliable = params.declare('input_reliable', False,
                              'reliable skeleton subscription (replay without loss) instead '
                              'of best-effort sensor-data QoS', read_only=True)
    if not reliable and depth == qos_profile_sensor_data.depth:
        return qos_profile_sensor_data
    return QoSProfile(depth=int(depth), history=HistoryPolicy.KEEP_LAST,
                      reliability=(ReliabilityPolicy.RELIABLE if reliable
                                   else ReliabilityPolicy.BEST_EFFORT))
