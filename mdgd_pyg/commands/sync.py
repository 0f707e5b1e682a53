"""``mdgd sync GRAPH --method M --out DIR``: synchronise a pose graph file with a classical or the learned method.

GRAPH is a 3D g2o / TORO file (read by :mod:`mdgd_pyg.io.g2o`; edges weighted by their information as in SE-Sync,
``--unweighted`` to ignore it; 2D files are refused) or a saved :class:`~mdgd_pyg.data.PoseGraph` (``torch.save``
file ``.pt``). Writes ``DIR/graph.g2o`` (the synchronised vertices and the input edges) and ``DIR/poses.json``
(scan -> world poses).

The learned method (``--method mdgd``) reads per-edge confidences ``[overlap, ICR, IPR]``, which a g2o / TORO file
does not have. ``--confidence`` picks their source (docs/method.md §12.5): ``auto`` (default) takes the graph's own
(a saved PoseGraph with ``edge_conf``), else derives them from the information matrices (``info``: the edges ranked
by information, mapped onto the network's training distribution of the three inputs; all edges alike when the
information is the same everywhere), else ``constant`` (e.g. with ``--unweighted``).
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

from mdgd_pyg.errors import FormatError, MdgdError

_PT_SUFFIXES = (".pt", ".pth")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("sync", help="synchronise a pose graph (g2o/TORO or saved PoseGraph)",
                              description=__doc__.splitlines()[0])
    p.add_argument("graph", type=Path, help="pose graph: .g2o / TORO .graph/.txt, or a torch.save'd PoseGraph .pt")
    p.add_argument("--method", default="hr-irls",
                   help="eig-se3, spectral, rotavg, l1-irls, hr-irls (default), hara, gtsam, shonan, lits, mdgd (the "
                        "learned synchroniser, see --confidence), mdgd-rot (learned, for camera rotation graphs), or "
                        "a registered one")
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument("--opt", action="append", default=[], metavar="KEY=VALUE",
                   help="method option, e.g. --opt iters=100 --opt loss=\"'none'\" (Python literal values)")
    p.add_argument("--unweighted", action="store_true", help="ignore the g2o information matrices")
    p.add_argument("--confidence", choices=("auto", "given", "info", "constant"), default=None,
                   help="--method mdgd only: where its per-edge [overlap, ICR, IPR] inputs come from. auto "
                        "(default): the graph's own edge_conf if it has them (a saved PoseGraph), else 'info' if "
                        "the file has information matrices, else 'constant'. given: the graph's edge_conf (error if "
                        "absent). info: each edge's information (log geometric mean of SE-Sync's rotation and "
                        "translation precisions), soft-ranked within each connected component (ratios under 2x "
                        "count partly as ties) and mapped onto the quantiles of the network's training inputs (more "
                        "information: higher overlap and ICR, lower IPR); equal information gives the constant; "
                        "meant for registration graphs, where little information marks a doubtful pair (on "
                        "outlier-free SLAM graphs prefer constant or a classical method). constant: the training "
                        "medians for every edge (the network then weighs edges by their geometry alone). See "
                        "docs/method.md section 12.5")
    p.set_defaults(run=run)
    return p


def _options(items: list[str]) -> dict:
    opts = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise MdgdError(f"--opt {item!r}: expected KEY=VALUE, e.g. --opt iters=100")
        try:
            opts[key] = ast.literal_eval(val)
        except (ValueError, SyntaxError):
            opts[key] = val  # a bare word is a string (e.g. --opt cost=gm)
    return opts


def _load(path: Path, weighted: bool):
    """``(PoseGraph, PoseGraphFile | None, node ids)``."""
    import torch

    from mdgd_pyg.io.g2o import PoseGraphFile, read_pose_graph_file
    from mdgd_pyg.sync import se_sync_weights

    if not path.exists():
        raise FormatError(f"{path}: no such pose-graph file")
    if path.suffix.lower() in _PT_SUFFIXES:
        try:
            G = torch.load(path, weights_only=False)
        except Exception as err:
            raise FormatError(
                f"{path}: cannot load a saved PoseGraph ({err}); save one with torch.save(graph, path)"
            ) from err
        if not hasattr(G, "edge_index") or not hasattr(G, "rel_pose"):
            raise FormatError(f"{path}: holds a {type(G).__name__}, not a PoseGraph with edge_index and rel_pose")
        ids = G.node_id.tolist() if getattr(G, "node_id", None) is not None else list(range(int(G.num_nodes)))
        return G, None, ids
    gf: PoseGraphFile = read_pose_graph_file(path)
    if not gf.edges:
        raise FormatError(f"{path}: no 3D edges (EDGE_SE3:QUAT or EDGE3) found")
    G = gf.to_pose_graph()
    if weighted:
        _, _, _, info = gf.edge_arrays()
        kappa, tau = se_sync_weights(info)
        G.edge_weight = torch.from_numpy(kappa)
        G.edge_trans_weight = torch.from_numpy(tau)
        G.edge_info = torch.from_numpy(info)
    return G, gf, gf.node_ids


def _edges_for_output(G, gf, ids) -> list:
    import numpy as np

    if gf is not None:
        return gf.edges
    # PoseGraph edge s -> t (rel_pose T_ts) is the g2o edge "t s T_ts".
    ei = G.edge_index.numpy()
    rel = G.rel_pose.double().numpy()
    info = G.edge_info.double().numpy() if getattr(G, "edge_info", None) is not None else None
    return [(ids[int(t)], ids[int(s)], rel[e], np.eye(6) if info is None else info[e])
            for e, (s, t) in enumerate(ei.T)]


def run(args) -> int:
    from mdgd_pyg.commands import check_out_dir

    check_out_dir(args.out)  # before the graph is read
    from mdgd_pyg.io.g2o import PoseGraphFile, se_sync_cost, write_g2o
    from mdgd_pyg.io.poses import write_poses_json
    from mdgd_pyg.sync import synchronize_components

    opts = _options(args.opt)
    if args.confidence is not None and args.method != "mdgd":
        raise MdgdError(f"--confidence is an option of --method mdgd, not of {args.method!r}")
    if args.method == "mdgd":
        opts.setdefault("confidence", args.confidence or "auto")
    G, gf, ids = _load(args.graph, not args.unweighted)
    try:
        res = synchronize_components(G, args.method, **opts)
    except TypeError as err:
        if "unexpected keyword argument" not in str(err):
            raise
        raise MdgdError(f"method {args.method!r} does not take that option ({err}); see its docstring") from err
    P = res.poses.numpy()
    args.out.mkdir(parents=True, exist_ok=True)
    out_file = PoseGraphFile(poses={v: P[k] for k, v in enumerate(ids)}, edges=_edges_for_output(G, gf, ids))
    write_g2o(args.out / "graph.g2o", out_file)
    names = getattr(G, "names", None) or [str(v) for v in ids]
    write_poses_json(args.out / "poses.json", names, P)
    msg = (f"{args.method}: {G.num_nodes} poses, {G.num_edges} edges, {res.num_components} component(s), "
           f"{res.seconds:.2f} s")
    if gf is not None and not args.unweighted:
        msg += f", SE-Sync cost {se_sync_cost(gf, out_file.poses):.6g}"
    used = sorted({d["confidence"] for d in res.info if "confidence" in d})
    if used:
        msg += f", confidences: {'/'.join(used)}"
    print(msg)
    if res.num_components > 1:
        print(f"note: the graph has {res.num_components} connected components; each has its own gauge "
              f"(roots {res.roots.tolist()}), so poses of different components are not related")
    print(f"wrote {args.out / 'graph.g2o'} and {args.out / 'poses.json'}")
    return 0
