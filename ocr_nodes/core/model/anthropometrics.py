"""
Anthropometric parameters of the two-link arm from body height and mass.

Thesis sec. 2.2.1 and appendices A/B: the arm is a two-link chain (upper arm; lower arm =
forearm + hand) whose segment lengths, masses and centres of mass are fractions of body
height H and body mass m taken from the tables of [Winter, 1990] (Table 4.1 of the
2nd edition, "Anthropometric data"):

====================  ===============  ================  ==========================
segment               length / H       mass / m          CoM from proximal end
====================  ===============  ================  ==========================
upper arm             0.186            0.028             0.436 of upper-arm length
forearm               0.146            0.016             --
hand                  0.108            0.006             --
forearm + hand        0.146 + 0.108    0.022             0.682 of *forearm* length
====================  ===============  ================  ==========================

Winter defines the forearm-and-hand segment from the elbow axis to the ulnar styloid
(the wrist), so its centre of mass lies at 0.682 x 0.146 H from the elbow, i.e. inside the
forearm; the link length L2 used for kinematics is forearm + hand = 0.254 H (hand position =
end of the hand, eq. (A.4)).

Links are uniform cylinders (eq. (A.10)). The radius of each cylinder follows from its mass,
its length and Winter's segment density (Table 4.1: upper arm 1.07, forearm and hand
1.14 kg/l): r = sqrt(m_i / (rho_i * pi * L_i)). For H = 1.75 m, m = 70 kg this gives
r1 = 4.2 cm and r2 = 3.1 cm, close to measured mid-segment girths.

Inertia tensors are about each link's centre of mass, in the link frame whose axes are the
base axes in the reference pose (arm straight along -y, Fig. 2.1), so the cylinder axis is
y::

    I_xx = I_zz = m_i (L_i^2 + 3 r_i^2) / 12,      I_yy = m_i r_i^2 / 2.

Note: the thesis's eq. (A.10) prints the axial moment as I_yy = m_i r_i^2 / 12; the
moment of a uniform solid cylinder about its own axis is m_i r_i^2 / 2, which is used here.
(Like the thesis, the inertia of a uniform cylinder is combined with Winter's off-centre
CoM; the transverse moment is taken about the CoM.)
"""
from dataclasses import asdict, dataclass
import math

# Winter (1990), Table 4.1: segment length / body height
UPPER_ARM_LENGTH_FRACTION = 0.186
FOREARM_LENGTH_FRACTION = 0.146
HAND_LENGTH_FRACTION = 0.108
# segment mass / body mass
UPPER_ARM_MASS_FRACTION = 0.028
FOREARM_HAND_MASS_FRACTION = 0.022  # forearm 0.016 + hand 0.006
# centre of mass from the proximal joint / segment length (Winter's segment definitions)
UPPER_ARM_COM_FRACTION = 0.436
FOREARM_HAND_COM_FRACTION = 0.682  # of the forearm length (elbow to ulnar styloid)
# segment densities, kg/m^3 (Winter Table 4.1), used to size the cylinders
UPPER_ARM_DENSITY = 1070.0
FOREARM_HAND_DENSITY = 1140.0
STANDARD_GRAVITY = 9.81

Tensor3 = tuple[tuple[float, float, float], tuple[float, float, float],
                tuple[float, float, float]]


def cylinder_inertia(mass, length, radius):
    """
    Inertia tensor of a uniform solid cylinder about its CoM, axis along y.

    Parameters
    ----------
    mass : float
        Mass in kg.
    length : float
        Cylinder length in m.
    radius : float
        Cylinder radius in m.

    Returns
    -------
    tuple of tuple of float
        3x3 diagonal tensor ``diag(I_t, I_a, I_t)`` with the transverse moment
        ``I_t = m (L^2 + 3 r^2) / 12`` (eq. (A.10)) and the axial moment ``I_a = m r^2 / 2``
        (eq. (A.10) prints ``m r^2 / 12``, which is not the moment of a solid cylinder).

    """
    transverse = mass * (length ** 2 + 3.0 * radius ** 2) / 12.0
    axial = mass * radius ** 2 / 2.0
    return ((transverse, 0.0, 0.0), (0.0, axial, 0.0), (0.0, 0.0, transverse))


@dataclass(frozen=True)
class ArmParams:
    """
    Inertial and geometric parameters of the two-link arm (Table A.1 / Table B.1).

    Attributes
    ----------
    height, mass : float
        Body height (m) and body mass (kg) the parameters were derived from.
    L1, L2 : float
        Link lengths (m): upper arm, lower arm (= forearm + hand).
    l1, l2 : float
        Distance of each link's CoM from its proximal joint (m).
    m1, m2 : float
        Link masses (kg).
    r1, r2 : float
        Radii of the cylinders (m).
    I1, I2 : tuple of tuple of float
        3x3 inertia tensors about each link's CoM, axes = base axes in the reference pose
        (link axis y), eqs. (A.9)-(A.10). For the planar arm the scalar moment is the
        transverse entry ``I[0][0]``.
    g : float
        Gravitational acceleration (m/s^2), acting along -z.

    """

    height: float
    mass: float
    L1: float
    L2: float
    l1: float
    l2: float
    m1: float
    m2: float
    r1: float
    r2: float
    I1: Tensor3
    I2: Tensor3
    g: float = STANDARD_GRAVITY

    def __post_init__(self):
        for name in ('L1', 'L2', 'l1', 'l2', 'm1', 'm2', 'r1', 'r2'):
            if not getattr(self, name) > 0.0:
                raise ValueError(f'ArmParams.{name} must be positive, got {getattr(self, name)}')
        if self.l1 > self.L1 or self.l2 > self.L2:
            raise ValueError('centre of mass must lie on its link (l_i <= L_i)')
        for name in ('I1', 'I2'):
            tensor = getattr(self, name)
            if len(tensor) != 3 or any(len(row) != 3 for row in tensor):
                raise ValueError(f'ArmParams.{name} must be a 3x3 tuple of tuples')

    @property
    def forearm_length(self):
        """Elbow-to-wrist length (m), 0.146 H; the hand occupies the rest of L2."""
        return FOREARM_LENGTH_FRACTION * self.height

    def to_dict(self):
        """
        Return the model parameters in the thesis notation of Table A.1.

        Returns
        -------
        dict
            Keys ``L1 L2 l1 l2 m1 m2 I1 I2 g``; the tensors as nested lists.

        """
        full = asdict(self)
        out = {key: full[key] for key in ('L1', 'L2', 'l1', 'l2', 'm1', 'm2', 'g')}
        out['I1'] = [list(row) for row in self.I1]
        out['I2'] = [list(row) for row in self.I2]
        return out


def arm_params(height_m, mass_kg, g=STANDARD_GRAVITY):
    """
    Arm parameters of a subject from body height and mass (Winter 1990; thesis sec. 2.2.1).

    Parameters
    ----------
    height_m : float
        Body height H in m.
    mass_kg : float
        Body mass m in kg.
    g : float, optional
        Gravitational acceleration in m/s^2.

    Returns
    -------
    ArmParams
        L1 = 0.186 H, L2 = (0.146 + 0.108) H, l1 = 0.436 L1, l2 = 0.682 (0.146 H),
        m1 = 0.028 m, m2 = 0.022 m, cylinder radii from Winter's densities and the inertia
        tensors of eq. (A.10) (axial moment corrected to m r^2 / 2).

    """
    height_m = float(height_m)
    mass_kg = float(mass_kg)
    if not (height_m > 0.0 and mass_kg > 0.0):
        raise ValueError(f'height and mass must be positive, got {height_m}, {mass_kg}')
    upper = UPPER_ARM_LENGTH_FRACTION * height_m
    forearm = FOREARM_LENGTH_FRACTION * height_m
    lower = (FOREARM_LENGTH_FRACTION + HAND_LENGTH_FRACTION) * height_m
    m1 = UPPER_ARM_MASS_FRACTION * mass_kg
    m2 = FOREARM_HAND_MASS_FRACTION * mass_kg
    r1 = math.sqrt(m1 / (UPPER_ARM_DENSITY * math.pi * upper))
    r2 = math.sqrt(m2 / (FOREARM_HAND_DENSITY * math.pi * lower))
    return ArmParams(
        height=height_m, mass=mass_kg,
        L1=upper, L2=lower,
        l1=UPPER_ARM_COM_FRACTION * upper, l2=FOREARM_HAND_COM_FRACTION * forearm,
        m1=m1, m2=m2, r1=r1, r2=r2,
        I1=cylinder_inertia(m1, upper, r1), I2=cylinder_inertia(m2, lower, r2),
        g=float(g))


DEFAULT_HEIGHT_M = 1.75
DEFAULT_MASS_KG = 70.0


def default_params():
    """Return the parameters of the default subject (H = 1.75 m, m = 70 kg)."""
    return arm_params(DEFAULT_HEIGHT_M, DEFAULT_MASS_KG)
