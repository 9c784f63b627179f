"""Rosenbrock tableaus (ROS34PW2, Rodas4, Rodas5P) and the Radau IIA constants of the first stage."""

from __future__ import annotations

import numpy as np


# ----------------------------------------------------------------------------
# Methods
# ----------------------------------------------------------------------------
class _RosenbrockTableau:
    """Coefficients of a Rosenbrock(-W) method in the transformed form of Hairer & Wanner (IV.7, (7.4')).

    ``(I/(h gamma) - J) u_i = f(t + c_i h, y + sum_j a_ij u_j) + sum_j (C_ij / h) u_j + d_i h f_t``,
    ``y1 = y + sum_i m_i u_i``; the local error estimate is ``sum_i e_i u_i``
    (of order ``order_err + 1``).
    """

    def __init__(self, name, order, order_err, gamma, a, C, m, e, c, d, H=None, w_method=False):
        self.name, self.order, self.order_err, self.gamma = name, order, order_err, float(gamma)
        # dense output y(s) = (1-s) y0 + s (y1 + (1-s)(k_1 + s (k_2 + s k_3 ...))), k_j = sum_i H[j, i] u_i;
        # no H: cubic Hermite from y0, y1 and the fields at both ends
        self.H = np.zeros((0, len(m))) if H is None else np.asarray(H, dtype=float)
        self.a, self.C = np.asarray(a, dtype=float), np.asarray(C, dtype=float)
        self.m, self.e = np.asarray(m, dtype=float), np.asarray(e, dtype=float)
        self.c, self.d = np.asarray(c, dtype=float), np.asarray(d, dtype=float)
        self.stages = self.m.size
        self.w_method = w_method   # any Jacobian approximation keeps the order (informational)

    @classmethod
    def from_standard(cls, name, order, order_err, gamma, alpha, Gamma_lower, b, b_hat, w_method=False):
        """From ``(alpha_ij, gamma_ij, b, b_hat)`` of ``(I - h gamma J) k_i = h f(y + sum alpha_ij k_j) + h J sum gamma_ij k_j``."""
        s = len(b)
        Gam = np.diag(np.full(s, gamma)) + np.asarray(Gamma_lower, dtype=float)
        al = np.asarray(alpha, dtype=float)
        Ginv = np.linalg.inv(Gam)
        b, b_hat = np.asarray(b, dtype=float), np.asarray(b_hat, dtype=float)
        return cls(name, order, order_err, gamma, al @ Ginv, np.diag(1.0 / np.diag(Gam)) - Ginv, b @ Ginv,
                   (b - b_hat) @ Ginv, al.sum(axis=1), Gam.sum(axis=1), w_method=w_method)

    def arrays(self):
        return (self.a, self.C, self.m, self.e, self.c, self.d, self.H)


_G34 = np.zeros((4, 4))
_G34[1, 0] = -0.87173304301691801
_G34[2, 0] = -0.90338057013044082
_G34[2, 1] = 0.054180672388095326
_G34[3, 0] = 0.24212380706095346
_G34[3, 1] = -1.2232505839045147
_G34[3, 2] = 0.54526025533510214
_A34 = np.zeros((4, 4))
_A34[1, 0] = 0.87173304301691801
_A34[2, 0] = 0.84457060015369423
_A34[2, 1] = -0.11299064236484185
_A34[3, 2] = 1.0
#: ROS34PW2 (Rang & Angermann, BIT 45 (2005) 761-787): Rosenbrock-W, 4 stages, order 3(2),
#: L-stable, stiffly accurate; any Jacobian approximation keeps the order.
ROS34PW2 = _RosenbrockTableau.from_standard(
    "ROS34PW2", 3, 2, 0.43586652150845900, _A34, _G34,
    b=[0.24212380706095346, -1.2232505839045147, 1.5452602553351020, 0.43586652150845900],
    b_hat=[0.37810903145819369, -0.096042292212423178, 0.5, 0.21793326075422950], w_method=True,
)


def _rodas4():
    a = np.zeros((6, 6))
    a5 = [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950]
    a[1, 0] = 1.544000000000000
    a[2, :2] = [0.9466785280815826, 0.2557011698983284]
    a[3, :3] = [3.314825187068521, 2.896124015972201, 0.9986419139977817]
    a[4, :4] = a5
    a[5, :5] = a5 + [1.0]
    C = np.zeros((6, 6))
    C[1, 0] = -5.668800000000000
    C[2, :2] = [-2.430093356833875, -0.2063599157091915]
    C[3, :3] = [-0.1073529058151375, -9.594562251023355, -20.47028614809616]
    C[4, :4] = [7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160]
    C[5, :5] = [8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136, -6.058818238834054]
    H = [[10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823, 1.025137723295662, 0.0],
         [-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386, -6.594389125716872, 0.0]]
    return _RosenbrockTableau("Rodas4", 4, 3, 0.25, a, C, a5 + [1.0, 1.0], [0, 0, 0, 0, 0, 1.0],
                              [0, 0.386, 0.21, 0.63, 1.0, 1.0], [0.25, -0.1043, 0.1035, -0.03620000000000023, 0, 0],
                              H=H)


def _rodas5p():
    a = np.zeros((8, 8))
    a6 = [-7.502846399306121, 2.561846144803919, -11.627539656261098, -0.18268767659942256, 0.030198172008377946]
    a[1, 0] = 3.0
    a[2, :2] = [2.849394379747939, 0.45842242204463923]
    a[3, :3] = [-6.954028509809101, 2.489845061869568, -10.358996098473584]
    a[4, :4] = [2.8029986275628964, 0.5072464736228206, -0.3988312541770524, -0.04721187230404641]
    a[5, :5] = a6
    a[6, :6] = a6 + [1.0]
    a[7, :7] = a6 + [1.0, 1.0]
    C = np.zeros((8, 8))
    C[1, 0] = -14.155112264123755
    C[2, :2] = [-17.97296035885952, -2.859693295451294]
    C[3, :3] = [147.12150275711716, -1.41221402718213, 71.68940251302358]
    C[4, :4] = [165.43517024871676, -0.4592823456491126, 42.90938336958603, -5.961986721573306]
    C[5, :5] = [24.854864614690072, -3.0009227002832186, 47.4931110020768, 5.5814197821558125, -0.6610691825249471]
    C[6, :6] = [30.91273214028599, -3.1208243349937974, 77.79954646070892, 34.28646028294783, -19.097331116725623,
                -28.087943162872662]
    C[7, :7] = [37.80277123390563, -3.2571969029072276, 112.26918849496327, 66.9347231244047, -40.06618937091002,
                -54.66780262877968, -9.48861652309627]
    return _RosenbrockTableau(
        "Rodas5P", 5, 4, 0.21193756319429014, a, C, a6 + [1.0, 1.0, 1.0], [0, 0, 0, 0, 0, 0, 0, 1.0],
        [0, 0.6358126895828704, 0.4095798393397535, 0.9769306725060716, 0.4288403609558664, 1.0, 1.0, 1.0],
        [0.21193756319429014, -0.42387512638858027, -0.3384627126235924, 1.8046452872882734, 2.325825639765069, 0, 0, 0],
        H=[[25.948786856663858, -2.5579724845846235, 10.433815404888879, -2.3679251022685204, 0.524948541321073,
            1.1241088310450404, 0.4272876194431874, -0.17202221070155493],
           [-9.91568850695171, -0.9689944594115154, 3.0438037242978453, -24.495224566215796, 20.176138334709044,
            15.98066361424651, -6.789040303419874, -6.710236069923372],
           [11.419903575922262, 2.8879645146136994, 72.92137995996029, 80.12511834622643, -52.072871366152654,
            -59.78993625266729, -0.15582684282751913, 4.883087185713722]])


#: Rodas4 (Hairer & Wanner, rodas.f): 6 stages, order 4(3), L-stable, stiffly accurate.
RODAS4 = _rodas4()
#: Rodas5P (Steinebach 2023): 8 stages, order 5(4), L-stable, stiffly accurate.
RODAS5P = _rodas5p()
_METHODS = {"ros34pw2": ROS34PW2, "rodas4": RODAS4, "rodas5p": RODAS5P}

# Radau IIA, 3 stages (order 5), and the error estimate of Hairer & Wanner's RADAU5.
_S6 = np.sqrt(6.0)
_RADAU_C = np.array([(4.0 - _S6) / 10.0, (4.0 + _S6) / 10.0, 1.0])
_RADAU_A = np.array([
    [(88.0 - 7.0 * _S6) / 360.0, (296.0 - 169.0 * _S6) / 1800.0, (-2.0 + 3.0 * _S6) / 225.0],
    [(296.0 + 169.0 * _S6) / 1800.0, (88.0 + 7.0 * _S6) / 360.0, (-2.0 - 3.0 * _S6) / 225.0],
    [(16.0 - _S6) / 36.0, (16.0 + _S6) / 36.0, 1.0 / 9.0],
])
_RADAU_DD = np.array([-(13.0 + 7.0 * _S6) / 3.0, (-13.0 + 7.0 * _S6) / 3.0, -1.0 / 3.0])
_RADAU_U1 = 30.0 / (6.0 + 81.0 ** (1.0 / 3.0) - 9.0 ** (1.0 / 3.0))
