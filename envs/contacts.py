"""C MuJoCo's plane-capsule contact frame for MJX (``env.physics.faithful_contacts``, default on).

What it replaces, and why. Both MJX colliders for a capsule on a plane, the JAX one
(``mujoco/mjx/_src/collision_primitive.py: plane_capsule``) and MuJoCo Warp's bundled in mujoco-mjx
(``mujoco_warp/_src/collision_primitive_core.py: plane_capsule``), take the contact's first tangent
as the capsule axis projected on the plane, normalised, EXCEPT when that projection is shorter than
0.5 (a capsule steeper than 60 degrees from the plane: an Ant foot at the start of 12-13% of its
random-action transitions): then a fixed world axis, (0, 1, 0) or (0, 0, 1). C MuJoCo
(``mjc_PlaneCapsule`` copies the capsule axis into the tangent, ``mju_makeFrame`` removes its normal
part and normalises it) always keeps the projected axis; only where the projection vanishes (norm <
mjMINVAL, a capsule exactly normal to the plane) does ``mju_normalize3`` put (1, 0, 0). With
pyramidal friction cones (every gym and DMC model here) the tangent orients the friction pyramid
about the normal, so the two give different friction forces: our ``ant`` was not gymnasium's Ant-v5
at contacts (docs/envs.md, "What differs from gymnasium"). Nothing else changes: distances and
positions are MJX's own code (``_plane_sphere``).

How it is installed. MJX's JAX collision table (``collision_driver._COLLISION_FUNC``) is global to
the process, so ``install()`` puts ONE dispatcher at its (PLANE, CAPSULE) entry, and the choice is
baked into each model: ``mark(model)`` adds the custom numeric ``mjxrl_faithful_plane_capsule = 1`` to
an ``mjx.Model`` (the mechanism of MJX's own per-model switches ``max_contact_points`` and
``max_geom_pairs``); the dispatcher runs C's frame for a marked model and MJX's untouched
``plane_capsule`` for any other, so envs with the flag on and off coexist in one process
(``tests/test_envs.py::test_faithful_contacts_switch``). ``for_jax_model`` does both.

MuJoCo Warp: its kernels are built from a process-global table (``_PRIMITIVE_COLLISIONS``) with no
room for a per-model flag, so ``for_warp()`` swaps the (PLANE, CAPSULE) entry for a copy of MuJoCo
Warp's wrapper that calls the corrected frame, for the whole process. The first warp env of a process
decides; a later warp env asking for the other setting is refused (its kernels and cached graphs
would silently be the first one's).
"""


import mujoco
import numpy as np
from mujoco.mjx._src import collision_driver, collision_primitive, support
from mujoco.mjx._src.collision_types import GeomInfo
from mujoco.mjx._src.types import GeomType

__all__ = ["FLAG", "install", "mark", "is_marked", "for_jax_model", "for_warp", "plane_capsule_c"]

#: Custom numeric that marks an mjx.Model for C's plane-capsule frame (read by the dispatcher).
FLAG = "mjxrl_faithful_plane_capsule"
_KEY = (GeomType.PLANE, GeomType.CAPSULE)
#: MJX's own collider, what an unmarked model keeps.
MJX_PLANE_CAPSULE = collision_primitive.plane_capsule


@collision_primitive.collider(ncon=2)
def plane_capsule_c(plane: GeomInfo, cap: GeomInfo):
    """Two contacts between a capsule and a plane, with C MuJoCo's contact frame."""
    import jax
    from jax import numpy as jp

    n, axis = plane.mat[:, 2], cap.mat[:, 2]
    # mju_makeFrame: tangent = capsule axis minus its normal part, normalised; mju_normalize3 gives
    # (1, 0, 0) where it vanishes. (MJX: a fixed world axis wherever its norm is < 0.5.)
    b = axis - n * jp.dot(n, axis)
    b_norm = jp.linalg.norm(b)
    b = jp.where(b_norm < mujoco.mjMINVAL, jp.array([1.0, 0.0, 0.0]), b / jp.maximum(b_norm, mujoco.mjMINVAL))
    frame = jp.array([[n, b, jp.cross(n, b)]])
    segment = axis * cap.size[1]
    collisions = []
    for offset in [segment, -segment]:  # MJX's code from here on
        dist, pos = collision_primitive._plane_sphere(n, plane.pos, cap.pos + offset, cap.size[0])
        collisions.append((jp.expand_dims(dist, axis=0), jp.expand_dims(pos, axis=0), frame))
    return jax.tree_util.tree_map(lambda *x: jp.concatenate(x), *collisions)


def is_marked(m) -> bool:
    """Whether ``m`` (mjx.Model or MjModel) asks for C's plane-capsule frame."""
    # (not collision_driver._numeric: it indexes numeric_data by the numeric's id, not its address)
    i = support.name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, FLAG)
    return i >= 0 and float(np.asarray(m.numeric_data)[int(m.numeric_adr[i])]) == 1.0


def _dispatch(m, d, key, geom):
    """MJX's (PLANE, CAPSULE) table entry: C's frame for a marked model, MJX's own otherwise."""
    fn = plane_capsule_c if is_marked(m) else MJX_PLANE_CAPSULE
    return fn(m, d, key, geom)


_dispatch.ncon = 2


def install() -> None:
    """Put the dispatcher into MJX's JAX collision table (idempotent; unmarked models unaffected)."""
    current = collision_driver._COLLISION_FUNC[_KEY]
    if current is _dispatch:
        return
    if current is not MJX_PLANE_CAPSULE:
        raise RuntimeError(f"MJX's (PLANE, CAPSULE) collider was replaced by someone else ({current!r})")
    collision_driver._COLLISION_FUNC[_KEY] = _dispatch


def mark(model):
    """``model`` (an ``mjx.Model`` on the JAX pipeline) with the custom numeric ``FLAG = 1`` appended."""
    if is_marked(model):
        return model
    return model.replace(
        nnumeric=model.nnumeric + 1,
        numeric_adr=np.append(model.numeric_adr, model.numeric_data.size).astype(model.numeric_adr.dtype),
        numeric_data=np.append(model.numeric_data, 1.0).astype(model.numeric_data.dtype),
        name_numericadr=np.append(model.name_numericadr, len(model.names)).astype(
            model.name_numericadr.dtype
        ),
        names=model.names + FLAG.encode() + b"\x00",
    )


def for_jax_model(model, faithful: bool):
    """The JAX-pipeline ``model`` as ``env.physics.faithful_contacts`` asks (marked, or as it is)."""
    if not faithful:
        return model
    install()
    return mark(model)


# ----------------------------------------------------------------------------------------------------
# MuJoCo Warp

_WARP_STATE: dict[str, bool] = {}


def _warp_wrapper():
    """A copy of MuJoCo Warp's ``plane_capsule_wrapper`` whose frame is C's (built on first use)."""
    import warp as wp
    from mujoco.mjx.third_party.mujoco_warp._src import collision_primitive as mjw_prim
    from mujoco.mjx.third_party.mujoco_warp._src.collision_core import Geom, write_contact
    from mujoco.mjx.third_party.mujoco_warp._src.collision_primitive_core import mat23f, plane_sphere
    from mujoco.mjx.third_party.mujoco_warp._src.types import MJ_MINVAL, vec5

    @wp.func
    def plane_capsule_frame_c(n: wp.vec3, axis: wp.vec3) -> wp.mat33:
        # mju_makeFrame: the projected capsule axis always (MuJoCo Warp: a world axis if its norm < 0.5)
        b = axis - n * wp.dot(n, axis)
        b_norm = wp.length(b)
        if b_norm < MJ_MINVAL:
            b = wp.vec3(1.0, 0.0, 0.0)
        else:
            b = b / b_norm
        c = wp.cross(n, b)
        return wp.mat33(n[0], n[1], n[2], b[0], b[1], b[2], c[0], c[1], c[2])

    @wp.func
    def plane_capsule_wrapper_c(
        naconmax_in: int,
        plane: Geom,
        cap: Geom,
        worldid: int,
        margin: float,
        gap: float,
        condim: int,
        friction: vec5,
        solref: wp.vec2,
        solreffriction: wp.vec2,
        solimp: vec5,
        adhesion: float,
        geoms: wp.vec2i,
        pairid: wp.vec2i,
        contact_dist_out: wp.array[float],
        contact_pos_out: wp.array[wp.vec3],
        contact_frame_out: wp.array[wp.mat33],
        contact_includemargin_out: wp.array[float],
        contact_friction_out: wp.array[vec5],
        contact_solref_out: wp.array[wp.vec2],
        contact_solreffriction_out: wp.array[wp.vec2],
        contact_solimp_out: wp.array[vec5],
        contact_dim_out: wp.array[int],
        contact_geom_out: wp.array[wp.vec2i],
        contact_efc_address_out: wp.array2d[int],
        contact_worldid_out: wp.array[int],
        contact_type_out: wp.array[int],
        contact_geomcollisionid_out: wp.array[int],
        contact_adhesion_out: wp.array[float],
        nacon_out: wp.array[int],
    ):
        # MuJoCo Warp's plane_capsule_wrapper + plane_capsule, with the frame above
        axis = wp.vec3(cap.rot[0, 2], cap.rot[1, 2], cap.rot[2, 2])
        frame = plane_capsule_frame_c(plane.normal, axis)
        segment = axis * cap.size[1]
        dist1, pos1 = plane_sphere(plane.normal, plane.pos, cap.pos + segment, cap.size[0])
        dist2, pos2 = plane_sphere(plane.normal, plane.pos, cap.pos - segment, cap.size[0])
        dist = wp.vec2(dist1, dist2)
        pos = mat23f(pos1[0], pos1[1], pos1[2], pos2[0], pos2[1], pos2[2])
        for i in range(2):
            write_contact(
                naconmax_in, i, dist[i], pos[i], frame, margin, gap, condim, friction, solref,
                solreffriction, solimp, adhesion, geoms, pairid, worldid, contact_dist_out,
                contact_pos_out, contact_frame_out, contact_includemargin_out, contact_friction_out,
                contact_solref_out,
                contact_solreffriction_out, contact_solimp_out, contact_dim_out, contact_geom_out,
                contact_efc_address_out, contact_worldid_out, contact_type_out,
                contact_geomcollisionid_out, contact_adhesion_out, nacon_out,
            )

    return mjw_prim, plane_capsule_wrapper_c


def for_warp(faithful: bool) -> None:
    """Set MuJoCo Warp's (process-global) plane-capsule collider: C's frame if ``faithful``.

    The first call of a process decides; a later call asking for the other setting raises ValueError
    (kernels and graphs already built for the first would be reused).
    """
    decided = _WARP_STATE.get("faithful")
    if decided is not None:
        if decided != faithful:
            raise ValueError(
                f"env.physics.faithful_contacts={faithful} on warp, but this process already runs warp with "
                f"faithful_contacts={decided}: MuJoCo Warp's collision table is global to the process; "
                "use one setting per process (or env.physics.impl=jax, where both coexist)"
            )
        return
    from mujoco.mjx.third_party.mujoco_warp._src.types import GeomType as WGeomType

    key = (WGeomType.PLANE, WGeomType.CAPSULE)
    if faithful:
        mjw_prim, wrapper = _warp_wrapper()
        if mjw_prim._PRIMITIVE_COLLISIONS[key] is not mjw_prim.plane_capsule_wrapper:
            raise RuntimeError("MuJoCo Warp's (PLANE, CAPSULE) collider was replaced by someone else")
        mjw_prim._PRIMITIVE_COLLISIONS[key] = wrapper
    _WARP_STATE["faithful"] = faithful
