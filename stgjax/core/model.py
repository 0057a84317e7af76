"""The STG network (paper §III-C, eqs. 11-16) as flax modules.

Type-specific input projections lift the ego (4 features), actor (2) and
virtual-node (1) features to a common width; relation-specific graph attention
with edge features (one GAT per edge relation, messages summed at the
destination, a per-node-type root weight for the self connection, as PyTorch
Geometric's heterogeneous GATConv with ``edge_dim=1``) encodes G_k; actor
embeddings are sum-pooled (eq. 12), concatenated with the ego and flattened
virtual-node embeddings (eq. 13), decoded by an MLP to 2 N_V logits (eq. 14),
turned into two softmaxes (eq. 15) and inner products with V_s, V_d (eq. 16).
Each softmax's logits are first centred and scaled to a fixed root-mean-square
(``ModelConfig.logit_norm``): Adam moves every weight by about its step size,
so raw logits grow by tens per step, the softmax saturates on one node and its
gradient vanishes; normalised logits keep the softmax's sharpness bounded.

Two attention kernels compute the same function on the same parameters:
``"dense"`` exploits the fixed block layout of ``graph.layout`` (masked dense
softmax per relation block; no gathers or scatters) and ``"segment"`` runs
jraph-style segment softmax / segment sum over the GraphsTuple's edge list.
Masked logits use ``finfo.min`` (never -inf) and masked coefficients are
zeroed, so empty actor slots contribute nothing.

Every weight matrix is applied through ``matmul``, which lets the planner
take the weights' gradients after the rollout's scan, one matmul each
(``objective.value_and_grad``), instead of at every step inside it.
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import jraph

from stgjax.core import graph as G
from stgjax.core.config import ModelConfig

LEAKY_SLOPE = 0.2


def matmul(module: nn.Module, name: str, x: jax.Array, w: jax.Array) -> jax.Array:
    """``x @ w`` for the parameter ``w`` named ``name`` of ``module``.

    With a ``perturbations`` collection (``objective.rollout(..., probes=...)``:
    the deferred weight gradient), ``w`` is held constant here, ``x`` is sown
    into ``intermediates`` and a zero perturbation is added to the product,
    all three under the parameter's own path. The perturbation's gradient is
    dL/d(x @ w), so dL/dw = sum over the rollout's steps of x^T dL/d(x @ w) is
    one matmul after the scan instead of an outer product and an accumulation
    per step. Without the collection it is the plain product. (``init`` with
    every collection mutable, ``mutable=True``, creates the zero perturbations:
    their shapes are the probes'; a plain ``init`` creates only ``params``.)
    """
    perturbed = all(module.is_mutable_collection(c) for c in ("perturbations", "intermediates"))
    if not (perturbed or module.has_variable("perturbations", name)):
        return x @ w
    module.sow("intermediates", name, x, init_fn=lambda: None, reduce_fn=lambda _, new: new)
    return module.perturb(name, x @ jax.lax.stop_gradient(w))


class Dense(nn.Module):
    """``nn.Dense`` (the same parameters and initialisation) through ``matmul``."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        return matmul(self, "kernel", x, kernel) + bias


@jax.custom_jvp
def elu(x: jax.Array) -> jax.Array:
    """ELU (``nn.elu``), differentiated from its output: elu'(x) = 1 for
    y > 0, else y + 1, so the backward keeps y alone instead of a mask and
    exp(x) (fewer residuals in the rollout's scan)."""
    return nn.elu(x)


@elu.defjvp
def _elu_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    y = nn.elu(x)
    return y, t * jnp.where(y > 0, 1.0, y + 1.0)


def _masked_softmax(logits: jax.Array, mask: jax.Array, axis: int) -> jax.Array:
    """Softmax over ``axis`` of the entries where ``mask``; 0 elsewhere (and
    everywhere when no entry is valid)."""
    logits = jnp.where(mask, logits, jnp.finfo(logits.dtype).min)
    return jnp.where(mask, jax.nn.softmax(logits, axis=axis), 0.0)


class GATLayer(nn.Module):
    """One heterogeneous GAT layer on G_k.

    Attention logits are GAT's e_pq = LeakyReLU(u_src . h_q + u_dst . h_p +
    c x_pq) with the attention vectors folded into the projections (u = W^T a,
    untied), so each node type needs a single matmul per layer:

    - ego: [u_dst of actor->ego | W of ego->actor, ego->V_s, ego->V_d | root]
    - actor: [W of actor->ego | u_src of actor->ego | root]
    - V_s (V_d): [W of the chain | u_src | u_dst | root]

    Relations with one incoming edge per destination (ego -> actor / V_s /
    V_d) have coefficient 1 whatever the logits, so they need no attention.

    Attributes:
      width: output width (heads x per-head width).
      heads: attention heads.
      kernel: ``"dense"`` or ``"segment"``.
      n_virtual: N_V (fixes the block layout).
    """

    width: int
    heads: int
    kernel: str
    n_virtual: int

    @nn.compact
    def __call__(self, h: jax.Array, g: jraph.GraphsTuple) -> tuple[jax.Array, jax.Array]:
        """Args: h (n, D) node embeddings; g the step graph.

        Returns:
          (n, width) new embeddings (before the activation) and (A, heads)
          actor -> ego attention coefficients.
        """
        d_in, n_h, w = h.shape[-1], self.heads, self.width
        init = nn.initializers.lecun_normal()
        p = dict(
            ego=self.param("ego", init, (d_in, n_h + 4 * w)),
            actor=self.param("actor", init, (d_in, 2 * w + n_h)),
            vs=self.param("vs", init, (d_in, 2 * w + 2 * n_h)),
            vd=self.param("vd", init, (d_in, 2 * w + 2 * n_h)),
            bias=self.param("bias", nn.initializers.zeros, (G.N_NODE_TYPES, w)),
            c_edge=self.param("c_edge", nn.initializers.normal(1.0), (G.N_RELATIONS, n_h)),
        )
        if self.kernel == "dense":
            project = lambda name, x: matmul(self, name, x, p[name])  # noqa: E731
            return _dense_kernel(p, project, h, g, n_h, w, self.n_virtual)
        return _segment_kernel(p, h, g, n_h, w, self.n_virtual)


def _split(x: jax.Array, sizes: list[int]) -> list[jax.Array]:
    """``x`` cut along its last axis into consecutive pieces of ``sizes``."""
    out, i = [], 0
    for size in sizes:
        out.append(x[..., i : i + size])
        i += size
    return out


def _dense_kernel(
    params: dict,
    project: Callable[[str, jax.Array], jax.Array],
    h: jax.Array,
    g: jraph.GraphsTuple,
    n_heads: int,
    width: int,
    n_virtual: int,
) -> tuple[jax.Array, jax.Array]:
    """The layer on the fixed block layout: per relation block a masked dense
    softmax, no gathers or scatters (the default; fastest on CPU).

    Args:
      params: the layer's weights by name (``GATLayer``): ``ego`` (D, H + 4W),
        ``actor`` (D, 2W + H), ``vs`` / ``vd`` (D, 2W + 2H), ``bias`` (T, W),
        ``c_edge`` (R, H) the edge-feature weight c of each relation.
      project: (name, x) -> x @ params[name] (``matmul``).
      h: (n, D) node embeddings in ``graph.layout`` order (ego, A actors,
        N_V V_s, N_V V_d).
      g: the step graph (its edge features, masks and, for the segment
        kernel, senders / receivers / types).
      n_heads: H; width: W (H divides W); n_virtual: N_V.

    Returns:
      (n, W) new embeddings before the activation, and (A, H) the actor ->
      ego attention coefficients (0 on empty slots).
    """
    p, n_h, w, n_v = params, n_heads, width, n_virtual
    a = h.shape[0] - 1 - 2 * n_v
    f = w // n_h
    x_e, m_e = g.edges["x"][:, 0], g.edges["mask"]
    c = p["c_edge"]
    heads = lambda x: x.reshape(x.shape[:-1] + (n_h, f))  # noqa: E731
    att = lambda logit: nn.leaky_relu(logit, LEAKY_SLOPE)  # noqa: E731

    ego_dst, to_act, to_vs, to_vd, ego_root = _split(project("ego", h[0]), [n_h, w, w, w, w])
    w_act, act_src, act_root = _split(project("actor", h[1 : a + 1]), [w, n_h, w])

    # actor -> ego: masked softmax over the valid actors
    logit = att(act_src + ego_dst + c[G.REL_ACTOR_EGO] * x_e[:a, None])
    alpha = _masked_softmax(logit, m_e[:a, None], axis=0)  # (A, H)
    msg_ego = jnp.einsum("ah,ahf->hf", alpha, heads(w_act)).reshape(-1)

    def chain(h_v, name, rel, start):
        # each virtual node attends over its left and right neighbour
        m = n_v - 1
        fwd, bwd = x_e[start : start + m], x_e[start + m : start + 2 * m]
        w_v, src, dst, root = _split(project(name, h_v), [w, n_h, n_h, w])
        zero_w, zero_h, zero_e = jnp.zeros((1, w)), jnp.zeros((1, n_h)), jnp.zeros(1)
        w_left = jnp.concatenate([zero_w, w_v[:-1]])  # source j-1 of receiver j
        w_right = jnp.concatenate([w_v[1:], zero_w])  # source j+1 of receiver j
        src_left = jnp.concatenate([zero_h, src[:-1]])
        src_right = jnp.concatenate([src[1:], zero_h])
        e_left = jnp.concatenate([zero_e, fwd])[:, None]
        e_right = jnp.concatenate([bwd, zero_e])[:, None]
        # a softmax over two neighbours is a sigmoid of the logits' difference;
        # the end nodes have one neighbour, which takes all of the weight
        left = att(src_left + dst + c[rel] * e_left)  # (N_V, H)
        right = att(src_right + dst + c[rel] * e_right)
        idx = jnp.arange(n_v)[:, None]
        coef = jax.nn.sigmoid(left - right)  # the left neighbour's weight
        coef = jnp.where(idx == 0, 0.0, jnp.where(idx == n_v - 1, 1.0, coef))
        msg = coef[..., None] * heads(w_left) + (1.0 - coef)[..., None] * heads(w_right)
        return root + msg.reshape(n_v, w)

    off = 2 * a + 2 * n_v  # edge blocks: [A, A, N_V, N_V, 2(N_V-1), 2(N_V-1)]
    b = p["bias"]
    out = jnp.concatenate(
        [
            (ego_root + msg_ego + b[G.TYPE_EGO])[None],
            act_root + to_act + b[G.TYPE_ACTOR],
            chain(h[a + 1 : a + 1 + n_v], "vs", G.REL_VS_VS, off) + to_vs + b[G.TYPE_VS],
            chain(h[a + 1 + n_v :], "vd", G.REL_VD_VD, off + 2 * (n_v - 1)) + to_vd + b[G.TYPE_VD],
        ]
    )
    return out, alpha


def _segment_kernel(
    params: dict, h: jax.Array, g: jraph.GraphsTuple, n_heads: int, width: int, n_virtual: int
) -> tuple[jax.Array, jax.Array]:
    """The same layer over the edge list: gathers, segment softmax per
    (destination, relation), segment sum; works on any graph of these types.
    Arguments and result as ``_dense_kernel``'s.
    """
    p, n_h, w, n_v = params, n_heads, width, n_virtual
    n = h.shape[0]
    a = n - 1 - 2 * n_v
    f = w // n_h
    zeros_att = jnp.zeros((h.shape[1], n_h))
    e_dst, e_act, e_vs, e_vd, e_root = _split(p["ego"], [n_h, w, w, w, w])
    a_w, a_src, a_root = _split(p["actor"], [w, n_h, w])
    s_w, s_src, s_dst, s_root = _split(p["vs"], [w, n_h, n_h, w])
    d_w, d_src, d_dst, d_root = _split(p["vd"], [w, n_h, n_h, w])
    # per relation: message weights, source and destination attention vectors
    w_msg = jnp.stack([a_w, e_act, e_vs, e_vd, s_w, d_w])  # (R, D, W)
    u_src = jnp.stack([a_src, zeros_att, zeros_att, zeros_att, s_src, d_src])  # (R, D, H)
    u_dst = jnp.stack([e_dst, zeros_att, zeros_att, zeros_att, s_dst, d_dst])
    w_root = jnp.stack([e_root, a_root, s_root, d_root])  # (T, D, W)
    send, recv = g.senders, g.receivers
    rel, mask, x_e = g.edges["type"], g.edges["mask"], g.edges["x"][:, 0]
    h_src, h_dst = h[send], h[recv]
    logit = jnp.einsum("ed,edh->eh", h_src, u_src[rel]) + jnp.einsum(
        "ed,edh->eh", h_dst, u_dst[rel]
    )
    logit = nn.leaky_relu(logit + p["c_edge"][rel] * x_e[:, None], LEAKY_SLOPE)
    logit = jnp.where(mask[:, None], logit, jnp.finfo(logit.dtype).min)
    segment = recv * G.N_RELATIONS + rel  # softmax per (destination, relation)
    alpha = jraph.segment_softmax(logit, segment, num_segments=n * G.N_RELATIONS)
    alpha = jnp.where(mask[:, None], alpha, 0.0)
    msgs = jnp.einsum("ed,edk->ek", h_src, w_msg[rel]).reshape(-1, n_h, f)
    msg = jraph.segment_sum(alpha[..., None] * msgs, recv, num_segments=n).reshape(n, w)
    node_type = g.nodes["type"]
    rooted = jnp.einsum("nd,ndk->nk", h, w_root[node_type]) + p["bias"][node_type]
    return rooted + msg, alpha[:a]  # edges 0..A-1 are actor -> ego


class STGNet(nn.Module):
    """G_k, V_s, V_d -> y_{k+1} = (s, d) of the ego, eqs. (11)-(16)."""

    cfg: ModelConfig

    @nn.compact
    def __call__(
        self, g: jraph.GraphsTuple, v_s: jax.Array, v_d: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """Args:
          g: the step graph (``graph.build_graph``).
          v_s, v_d: (N_V,) virtual nodes [m].

        Returns:
          y: (2,) next (s, d) [m], a convex combination of the virtual nodes;
          attention: (A,) actor -> ego coefficients of the last layer, mean
          over heads, 0 on empty slots.
        """
        c = self.cfg
        n_v, width = c.n_virtual, c.width
        x = g.nodes["x"]
        a = x.shape[0] - 1 - 2 * n_v
        # type-specific input projections in one matmul: each type reads its own
        # features (ego 4, actor 2, V_s / V_d 1) and its own block of columns
        w_in = self.param("w_in", nn.initializers.lecun_normal(), (G.NODE_FEATURES, 4 * width))
        b_in = self.param("b_in", nn.initializers.zeros, (4 * width,))
        # (unused feature columns are zero-padded by graph.build_graph)
        lifted = (matmul(self, "w_in", x, w_in) + b_in).reshape(-1, 4, width)
        h = elu(
            jnp.concatenate(
                [
                    lifted[:1, G.TYPE_EGO],
                    lifted[1 : a + 1, G.TYPE_ACTOR],
                    lifted[a + 1 : a + 1 + n_v, G.TYPE_VS],
                    lifted[a + 1 + n_v :, G.TYPE_VD],
                ]
            )
        )
        for i in range(c.layers):
            h, alpha = GATLayer(width, c.heads, c.attention, n_v, name=f"gat{i}")(h, g)
            h = elu(h)  # eq. (11)
        actor_mask = g.nodes["mask"][1 : a + 1]
        pooled = jnp.sum(jnp.where(actor_mask[:, None], h[1 : a + 1], 0.0), axis=0)  # eq. (12)
        phi = jnp.concatenate(
            [h[0], pooled, h[a + 1 : a + 1 + n_v].reshape(-1), h[a + 1 + n_v :].reshape(-1)]
        )  # eq. (13)
        z = elu(Dense(c.mlp_hidden, name="mlp0")(phi))
        z = Dense(2 * n_v, name="mlp1")(z)  # eq. (14)
        if c.logit_norm is not None:  # bounded sharpness: no saturated softmax
            z = z.reshape(2, n_v)
            z = z - z.mean(-1, keepdims=True)
            z = c.logit_norm * z / jnp.sqrt(jnp.mean(z**2, -1, keepdims=True) + 1.0)
            z = z.reshape(-1)
        w_s, w_d = jax.nn.softmax(z[:n_v]), jax.nn.softmax(z[n_v:])  # eq. (15)
        y = jnp.stack([w_s @ v_s, w_d @ v_d])  # eq. (16)
        attention = jnp.where(actor_mask, alpha.mean(-1), 0.0)
        return y, attention
