"""J_shaft dw/dt = T_veh + T_dyno (eq. 1), J_shaft = J_trans + J_dyno."""


class Shaft:
    __slots__ = ("j_dyno", "j_trans", "j", "w")

    def __init__(self, j_dyno: float, j_trans: float, w0: float = 0.0):
        self.j_dyno = j_dyno
        self.j_trans = j_trans
        self.j = j_dyno + j_trans
        self.w = w0

    def step(self, t_veh: float, t_dyno: float, dt: float) -> float:
        self.w += dt * (t_veh + t_dyno) / self.j
        return self.w
