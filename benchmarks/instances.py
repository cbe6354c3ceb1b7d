"""Instance files in and out: Kool et al.'s pickles, RL4CO's .npz, TSPLIB .tsp and CVRPLIB .vrp.

    from benchmarks.instances import read_instances, to_batch, file_cost
    instances = read_instances("data/tsplib/berlin52.tsp")      # a list of FileInstance
    batch = to_batch(instances)                                  # the policy's input, unit square

Every reader returns FileInstance records that keep the file's own units and node numbering, so a
solution found on the scaled copy is reported the way the file's community reports it:
- `coords` (nodes, 2) and `demand` (nodes,) in the file's units, CVRP depot first;
- `node_ids`: the file's number of each row (TSPLIB/CVRPLIB: the ids of NODE_COORD_SECTION;
  pickles and .npz: 0..n-1 for TSP, 0 = depot and 1..n the customers for CVRP, as Kool's code);
- `distance`: "EUC_2D" (TSPLIB's nint of each edge, the convention of the published optima),
  "CEIL_2D", or "float" (plain Euclidean, for the pickles and .npz).
The policy sees each instance moved into the unit square by its own bounding box: shifted to the
origin and divided by its larger side, one factor for both axes (an isometry up to scale, so the
order of tour lengths is unchanged). The policy was trained on points spread over the whole square:
a set in [0, 0.01]^2 left as it is would get random-quality tours. `rescale=False` passes the
coordinates as they are. Demands are divided by the capacity in float64, so the policy's feasibility
mask is exact to its float64 slack, 2^-36 ~ 1.5e-11 of the capacity (common.capacity_slack), and
`check_routes` re-checks every route exactly in the file's own units. The formats:
- Kool's pickle: TSP, a list of instances, each a list of [x, y]; CVRP, a list of tuples
  (depot [x, y], customers [[x, y], ...], demands [d, ...], capacity). Also a list of dicts with
  Kool's in-memory keys ("loc" or "locs"; CVRP also "depot", "demand" and "capacity", which when
  absent means demands already divided by it), or one dict of arrays with RL4CO's keys. Read with an
  unpickler that refuses every class, so a file cannot run code: these files hold plain lists.
- RL4CO's .npz: TSP {"locs": (N, n, 2)}; CVRP {"depot": (N, 2), "locs": (N, n, 2), "demand":
  (N, n), "capacity": (N,) or a scalar}, demands in units (rl4co.data.generate_data).
- TSPLIB .tsp (TYPE TSP) and CVRPLIB .vrp (TYPE CVRP): "KEY : VALUE" header lines, then
  NODE_COORD_SECTION, DEMAND_SECTION, DEPOT_SECTION (ids ended by -1), EOF. EUC_2D or CEIL_2D.
A malformed file is an InstanceError (a ValueError) naming the file and, for text files, the line.
"""

import math
import os
import pickle
from fractions import Fraction
from typing import NamedTuple, Optional

import numpy as np
import torch


class InstanceError(ValueError):
    pass


class FileInstance(NamedTuple):
    name: str  # TSPLIB NAME, or "<file stem>[i]" for the i-th instance of a pickle or .npz
    problem: str  # "tsp" or "cvrp"
    coords: np.ndarray  # (nodes, 2) float64, file units; CVRP: the depot first
    demand: Optional[np.ndarray]  # (nodes,) float64, file units, the depot's 0 first; None for TSP
    capacity: Optional[float]
    node_ids: list  # the file's number of each row
    distance: str  # "EUC_2D", "CEIL_2D" or "float"
    source: str  # the file it came from


# Beyond this, squared distances overflow float64 (1e308) long before any real data set gets there.
MAX_COORDINATE = 1e100


def check_instance_values(inst: FileInstance, where: str) -> None:
    """InstanceError for values no solver can use: NaN or infinite coordinates, fewer than 2 nodes,
    negative demands, a demand above the capacity (no route could serve it)."""
    if len(inst.coords) < 2:
        raise InstanceError(f"{where}: {len(inst.coords)} node(s), expected at least 2")
    if not np.isfinite(inst.coords).all():
        row = int(np.nonzero(~np.isfinite(inst.coords).all(1))[0][0])
        raise InstanceError(
            f"{where}: node {inst.node_ids[row]} has a non-finite coordinate {inst.coords[row].tolist()}"
        )
    if np.abs(inst.coords).max() > MAX_COORDINATE:
        row = int(np.abs(inst.coords).max(1).argmax())
        raise InstanceError(
            f"{where}: node {inst.node_ids[row]} has a coordinate {inst.coords[row].tolist()} beyond "
            f"+-{MAX_COORDINATE:g}: tour lengths would overflow; scale the file down"
        )
    if inst.problem == "cvrp":
        if not (math.isfinite(inst.capacity) and inst.capacity > 0):
            raise InstanceError(f"{where}: capacity {inst.capacity} is invalid: expected a number > 0")
        demand = inst.demand[1:]
        bad = np.nonzero(~np.isfinite(demand) | (demand < 0) | (demand > inst.capacity))[0]
        if len(bad):
            node = inst.node_ids[int(bad[0]) + 1]
            raise InstanceError(
                f"{where}: customer {node} has demand {demand[bad[0]]:g}: expected 0..capacity {inst.capacity:g}"
            )


# -- readers --------------------------------------------------------------------------------------


def read_instances(path: str) -> list:
    """The instances of one file, by its extension: .pkl/.pickle, .npz, .tsp, .vrp."""
    if not os.path.isfile(path):
        raise InstanceError(f"{path}: no such file")
    ext = os.path.splitext(path)[1].lower()
    readers = {".pkl": read_pickle, ".pickle": read_pickle, ".npz": read_npz, ".tsp": read_tsplib, ".vrp": read_tsplib}
    if ext not in readers:
        raise InstanceError(f"{path}: unknown extension {ext!r}: expected .pkl, .pickle, .npz, .tsp or .vrp")
    instances = readers[ext](path)
    if not instances:
        raise InstanceError(f"{path}: holds no instances")
    for index, inst in enumerate(instances):
        check_instance_values(inst, path if ext in (".tsp", ".vrp") else f"{path}, instance {index}")
    return instances


class _ListsOnly(pickle.Unpickler):
    def find_class(self, module, name):
        raise InstanceError(
            f"holds a Python object ({module}.{name}): Kool's format is plain lists (tolist()), read with no classes"
        )


def _stem(path: str) -> str:
    return os.path.splitext(os.path.basename(path))[0]


def read_pickle(path: str) -> list:
    try:
        with open(path, "rb") as f:
            data = _ListsOnly(f).load()
    except InstanceError as error:
        raise InstanceError(f"{path} {error}") from None
    except Exception as error:
        raise InstanceError(f"{path}: not a readable pickle ({type(error).__name__}: {error})") from None
    if isinstance(data, dict):  # one dict of arrays, RL4CO's keys
        return _from_arrays(path, data)
    if not isinstance(data, (list, tuple)) or not data:
        raise InstanceError(f"{path}: expected a non-empty list of instances, got {type(data).__name__}")
    instances = []
    for i, item in enumerate(data):
        where = f"{path}, instance {i}"
        if isinstance(item, dict):  # Kool's in-memory form: {"loc", "demand", "depot"}, or "locs"
            item = _from_kool_dict(item, where)
        try:
            if isinstance(item, tuple) or (len(item) == 4 and np.ndim(item[0]) == 1 and np.ndim(item[1]) == 2):
                depot, customers, demand, capacity = item  # Kool's CVRP tuple
                coords = np.vstack([np.asarray(depot, float)[None], np.asarray(customers, float)])
                demand = np.concatenate([[0.0], np.asarray(demand, float)])
                inst = FileInstance(
                    f"{_stem(path)}[{i}]",
                    "cvrp",
                    coords,
                    demand,
                    float(capacity),
                    list(range(len(coords))),
                    "float",
                    path,
                )
            else:
                coords = np.asarray(item, float)
                inst = FileInstance(
                    f"{_stem(path)}[{i}]", "tsp", coords, None, None, list(range(len(coords))), "float", path
                )
        except (TypeError, ValueError, OverflowError, IndexError) as error:
            raise InstanceError(
                f"{where}: expected a list of [x, y] (TSP) or (depot, customers, demands, capacity) (CVRP) ({error})"
            ) from None
        _check_shapes(inst, where)
        instances.append(inst)
    if len({inst.problem for inst in instances}) > 1:
        raise InstanceError(f"{path}: mixes TSP and CVRP instances")
    return instances


def _from_kool_dict(item: dict, where: str):
    """A dict instance -> the list form (TSP) or tuple form (CVRP) of Kool's pickles."""
    locs_key = "loc" if "loc" in item else "locs"
    if locs_key not in item:
        raise InstanceError(
            f"{where}: a dict instance needs 'loc' or 'locs' (CVRP also 'depot', 'demand'), got {sorted(item)}"
        )
    if "demand" not in item:
        return item[locs_key]
    if "depot" not in item:
        raise InstanceError(f"{where}: a CVRP dict instance needs 'depot' beside {locs_key!r} and 'demand'")
    return (item["depot"], item[locs_key], item["demand"], item.get("capacity", 1.0))


def _check_shapes(inst: FileInstance, where: str) -> None:
    if inst.coords.ndim != 2 or inst.coords.shape[1] != 2:
        raise InstanceError(f"{where}: coordinates must be (nodes, 2), got shape {inst.coords.shape}")
    if inst.problem == "cvrp" and inst.demand.shape != (len(inst.coords),):
        raise InstanceError(
            f"{where}: {len(inst.coords) - 1} customers but {len(inst.demand) - 1} demands: expected one per customer"
        )


def read_npz(path: str) -> list:
    try:
        data = dict(np.load(path, allow_pickle=False))
    except Exception as error:
        raise InstanceError(f"{path}: not a readable .npz ({type(error).__name__}: {error})") from None
    return _from_arrays(path, data)


def _from_arrays(path: str, data: dict) -> list:
    """RL4CO's arrays (an .npz, or a pickled dict of lists) -> instances."""
    if "locs" not in data:
        raise InstanceError(
            f"{path}: no 'locs' array: expected RL4CO's keys (locs; CVRP: depot, locs, demand, capacity)"
        )
    arrays = {}
    for key, value in data.items():
        try:
            arrays[key] = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise InstanceError(f"{path}: '{key}' is not numeric (dtype {value.dtype})") from None
    locs = arrays["locs"][None] if arrays["locs"].ndim == 2 else arrays["locs"]  # one instance, or N
    if locs.ndim != 3 or locs.shape[-1] != 2:
        raise InstanceError(f"{path}: 'locs' must be (N, n, 2) or (n, 2), got shape {arrays['locs'].shape}")
    count, n = locs.shape[:2]
    if count == 0:
        raise InstanceError(f"{path}: 'locs' holds no instances (shape {arrays['locs'].shape})")
    if "demand" not in arrays:
        return [
            FileInstance(f"{_stem(path)}[{i}]", "tsp", locs[i], None, None, list(range(n)), "float", path)
            for i in range(count)
        ]
    allowed = {"depot": [(count, 2)], "demand": [(count, n)], "capacity": [(count,), (count, 1), (), (1,)]}
    for key, shapes in allowed.items():
        if key not in arrays:
            raise InstanceError(
                f"{path}: a CVRP .npz needs 'depot', 'locs', 'demand' and 'capacity'; '{key}' is missing"
            )
        if arrays[key].shape not in shapes:
            raise InstanceError(
                f"{path}: '{key}' must have shape {' or '.join(map(str, shapes))} for 'locs' {locs.shape}, "
                f"got {arrays[key].shape}"
            )
    depot, demand = arrays["depot"], arrays["demand"]
    capacity = np.broadcast_to(arrays["capacity"].reshape(-1), (count,))
    return [
        FileInstance(
            f"{_stem(path)}[{i}]",
            "cvrp",
            np.vstack([depot[i][None], locs[i]]),
            np.concatenate([[0.0], demand[i]]),
            float(capacity[i]),
            list(range(n + 1)),
            "float",
            path,
        )
        for i in range(count)
    ]


SECTIONS = ("NODE_COORD_SECTION", "DEMAND_SECTION", "DEPOT_SECTION")
DISTANCES = ("EUC_2D", "CEIL_2D")
# Header keys read here (TSPLIB's own, and OPTIMAL, a note some copies carry; VEHICLES and NODE_COORD_TYPE only
# with values that change nothing, checked after the loop). Every other
# key is refused: DISTANCE / SERVICE_TIME / a binding VEHICLES are constraints the policy cannot keep,
# and a key this reader does not know may be one too; a constraint dropped in silence is a wrong answer.
INERT_KEYS = ("NAME", "COMMENT", "TYPE", "DIMENSION", "EDGE_WEIGHT_TYPE", "CAPACITY", "DISPLAY_DATA_TYPE",
              "EDGE_WEIGHT_FORMAT", "EDGE_DATA_FORMAT", "NODE_COORD_TYPE", "VEHICLES", "OPTIMAL")  # fmt: skip
CONSTRAINT_KEYS = {
    "DISTANCE": "a route-length limit (CVRPLIB's distance-constrained sets, CMT6-10, 13, 14)",
    "SERVICE_TIME": "a time at each customer, counted against the route-length limit",
}


def check_header(path: str, header: dict, line_of: dict, problem: str, dimension: int) -> None:
    """InstanceError naming a header key that makes the file another problem than plain TSP/CVRP: the first
    unknown or constraint key in file order, then a NODE_COORD_TYPE or VEHICLES value that changes the problem."""
    for key, value in header.items():
        where = f"{path}:{line_of[key]}"
        if key in CONSTRAINT_KEYS:
            raise InstanceError(
                f"{where}: {key} : {value} is not supported: {CONSTRAINT_KEYS[key]}; the policy solves plain "
                f"{problem.upper()} and its routes could break it"
            )
        if key not in INERT_KEYS:
            raise InstanceError(
                f"{where}: header key {key} is not known here and may be a constraint the policy cannot keep: "
                f"known are {', '.join(INERT_KEYS)} (delete the line if it is only a note)"
            )
    if header.get("NODE_COORD_TYPE", "TWOD_COORDS").upper() != "TWOD_COORDS":
        where = f"{path}:{line_of['NODE_COORD_TYPE']}"
        raise InstanceError(
            f"{where}: NODE_COORD_TYPE {header['NODE_COORD_TYPE']} is not supported: expected TWOD_COORDS"
        )
    if "VEHICLES" in header:
        # Every route serves a customer, so a fleet of one vehicle per customer can never bind; a smaller
        # one can, and the policy opens as many routes as the capacity needs without counting them.
        needed = dimension - 1 if problem == "cvrp" else 1
        vehicles = header["VEHICLES"]
        if not (vehicles.isdigit() and int(vehicles) >= needed):
            raise InstanceError(
                f"{path}:{line_of['VEHICLES']}: VEHICLES {vehicles} is not supported: a fleet limit the policy does "
                f"not count routes against (a fleet of at least {needed}, one per customer, cannot bind and is read)"
            )


def read_tsplib(path: str) -> list:
    """One TSPLIB .tsp (TYPE TSP) or CVRPLIB .vrp (TYPE CVRP) instance."""
    header, line_of, rows, section = {}, {}, {name: [] for name in SECTIONS}, None
    with open(path, encoding="utf-8-sig", errors="replace") as f:  # -sig: a byte-order mark is not a line
        lines = f.read().splitlines()
    for number, raw in enumerate(lines, 1):
        line, where = raw.strip(), f"{path}:{number}"
        if not line:
            continue
        if line == "EOF":
            break
        first, key = line.split()[0].rstrip(":"), line.split(":", 1)[0].strip()
        if first.endswith("_SECTION"):
            if first not in SECTIONS:
                raise InstanceError(f"{where}: section {first} is not supported: expected one of {', '.join(SECTIONS)}")
            section = first
        elif ":" in line and key.replace("_", "").isalpha():  # KEY : VALUE, or KEY: VALUE
            header[key.upper()], line_of[key.upper()], section = line.split(":", 1)[1].strip(), number, None
        elif section is None:
            raise InstanceError(f"{where}: expected a KEY : VALUE line or a *_SECTION, got {raw!r}")
        else:
            try:
                values = [float(token) for token in line.split()]
            except ValueError:
                raise InstanceError(f"{where}: expected numbers in {section}, got {raw!r}") from None
            width = {"NODE_COORD_SECTION": 3, "DEMAND_SECTION": 2, "DEPOT_SECTION": 1}[section]
            if len(values) != width:
                raise InstanceError(f"{where}: expected {width} numbers per line in {section}, got {raw!r}")
            if not (math.isfinite(values[0]) and values[0] == int(values[0])):
                raise InstanceError(f"{where}: expected an integer node id first in {section}, got {raw!r}")
            rows[section].append((number, [int(values[0])] + values[1:]))
    name = header.get("NAME", _stem(path))
    kind = header.get("TYPE", "").split()[0].upper() if header.get("TYPE") else ""
    if kind not in ("TSP", "CVRP"):
        raise InstanceError(f"{path}: TYPE {header.get('TYPE')!r} is not supported: expected TSP or CVRP")
    distance = header.get("EDGE_WEIGHT_TYPE", "").upper()
    if distance not in DISTANCES:
        raise InstanceError(
            f"{path}: EDGE_WEIGHT_TYPE {header.get('EDGE_WEIGHT_TYPE')!r} is not supported: expected {' or '.join(DISTANCES)}"
        )
    try:
        dimension = int(header["DIMENSION"])
    except (KeyError, ValueError):
        raise InstanceError(f"{path}: DIMENSION {header.get('DIMENSION')!r} is invalid: expected an integer") from None
    check_header(path, header, line_of, kind.lower(), dimension)
    nodes = rows["NODE_COORD_SECTION"]
    if len(nodes) != dimension:
        raise InstanceError(f"{path}: DIMENSION is {dimension} but NODE_COORD_SECTION has {len(nodes)} nodes")
    ids, seen = [int(values[0]) for _, values in nodes], set()
    for (number, _), node in zip(nodes, ids):
        if node in seen:
            raise InstanceError(f"{path}:{number}: node {node} appears twice in NODE_COORD_SECTION")
        seen.add(node)
    coords = np.array([values[1:] for _, values in nodes], dtype=float)
    if kind == "TSP":
        return [FileInstance(name, "tsp", coords, None, None, ids, distance, path)]
    try:
        capacity = float(header["CAPACITY"])
    except (KeyError, ValueError):
        raise InstanceError(f"{path}: CAPACITY {header.get('CAPACITY')!r} is invalid: expected a number") from None
    demand_of = {}
    for number, (node, demand) in rows["DEMAND_SECTION"]:
        if int(node) not in ids:
            raise InstanceError(f"{path}:{number}: demand of node {int(node)}, which NODE_COORD_SECTION does not have")
        demand_of[int(node)] = demand
    if len(demand_of) != dimension:
        raise InstanceError(f"{path}: DEMAND_SECTION gives {len(demand_of)} demands for {dimension} nodes")
    depots = [int(values[0]) for _, values in rows["DEPOT_SECTION"] if values[0] != -1]
    if len(depots) != 1 or depots[0] not in ids:
        raise InstanceError(f"{path}: DEPOT_SECTION lists {depots}: expected exactly one depot among the node ids")
    if demand_of[depots[0]] != 0:
        raise InstanceError(f"{path}: the depot {depots[0]} has demand {demand_of[depots[0]]:g}: expected 0")
    order = [ids.index(depots[0])] + [i for i in range(dimension) if ids[i] != depots[0]]  # the depot first
    ids = [ids[i] for i in order]
    demand = np.array([demand_of[node] for node in ids], dtype=float)
    return [FileInstance(name, "cvrp", coords[order], demand, capacity, ids, distance, path)]


# -- the policy's view: unit square, demands in units of capacity -----------------------------------


def bounding_box(coords: np.ndarray) -> tuple:
    """(offset (2,), factor): the policy's coordinates are (coords - offset) * factor, in [0, 1]^2 with
    one factor for both axes (1 / the larger side of the bounding box)."""
    low = coords.min(0)
    span = float((coords.max(0) - low).max())
    return low, (1.0 / span if span > 0 else 1.0)


def unit_square(coords: np.ndarray) -> np.ndarray:
    """Coordinates moved into [0, 1]^2 by their bounding box (`bounding_box`)."""
    offset, factor = bounding_box(coords)
    return (coords - offset) * factor


def to_batch(instances: list, device="cpu", rescale: bool = True) -> dict:
    """Instances of one problem and one size -> the policy's batch dict: coordinates in float32 (each
    instance in the unit square by its own bounding box; as they are with rescale=False), demands
    divided by the capacity in float64 (the feasibility mask is then exact to its float64 slack, 2^-36 ~
    1.5e-11 of the capacity: common.capacity_slack)."""
    sizes = {len(inst.coords) for inst in instances}
    if len(sizes) != 1:
        raise ValueError(f"to_batch needs instances of one size, got sizes {sorted(sizes)}: group them first")
    coords = [unit_square(inst.coords) if rescale else inst.coords for inst in instances]
    locs = torch.tensor(np.stack(coords), dtype=torch.float32)
    if instances[0].problem == "tsp":
        return {"locs": locs.to(device)}
    demand = np.stack([inst.demand / inst.capacity for inst in instances])
    return {"locs": locs.to(device), "demand": torch.tensor(demand, dtype=torch.float64, device=device)}


def edge_lengths(inst: FileInstance, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Lengths of the edges between rows a and b in the file's convention."""
    length = np.linalg.norm(inst.coords[a] - inst.coords[b], axis=-1)
    if inst.distance == "EUC_2D":
        return np.floor(length + 0.5)  # TSPLIB's nint
    if inst.distance == "CEIL_2D":
        return np.ceil(length)
    return length


def file_cost(inst: FileInstance, actions):
    """Cost in the file's units of a solution given as row indices: a TSP tour (closed), or a CVRP
    action sequence (0 = back to the depot; routes start and end at the depot). An int where the
    file's convention is integral (EUC_2D, CEIL_2D), else a float."""
    cost = float(file_costs(inst, actions))
    return int(cost) if inst.distance in DISTANCES else cost


def file_costs(inst: FileInstance, actions) -> np.ndarray:
    """`file_cost` of every solution in actions (..., T) at once, float64 (...)."""
    rows = np.asarray(actions, dtype=int)
    if inst.problem == "cvrp":
        depot = np.zeros((*rows.shape[:-1], 1), dtype=int)
        rows = np.concatenate([depot, rows, depot], axis=-1)  # (..., T + 2): from and back to the depot
    return edge_lengths(inst, rows, np.roll(rows, -1, axis=-1)).sum(-1)


def format_cost(cost) -> str:
    """A cost for a table: an integer exactly (86971874, not 8.69719e+07), a float with 9 digits."""
    return str(cost) if isinstance(cost, int) else f"{cost:.9g}"


def exact(value: float) -> Fraction:
    """The decimal a file wrote, exactly: the shortest repr of its float (12000.1, not 12000.10000000000036)."""
    return Fraction(repr(float(value)))


def check_routes(inst: FileInstance, actions) -> None:
    """InstanceError unless every route of a CVRP solution (row indices, 0 = the depot) carries at most
    the file's capacity, summed exactly in the file's units (integer or decimal demands, as written).
    A relative slack of 2^-40 lets through demands that no decimal writes exactly (a pickle's 7/30 +
    23/30 of a capacity 1 reads 1.00000000000000004); any real overload is far above it."""
    if inst.problem != "cvrp":
        return
    capacity, load, route = exact(inst.capacity) * (1 + Fraction(1, 2**40)), Fraction(0), []
    for row in [int(a) for a in actions] + [0]:
        if row == 0:
            if load > capacity:
                ids = [inst.node_ids[r] for r in route]
                raise InstanceError(
                    f"{inst.source}, instance {inst.name}: the route {ids} carries {float(load):.12g}, more than "
                    f"the capacity {inst.capacity:.12g}: no solution is printed for an overloaded route"
                )
            load, route = Fraction(0), []
        else:
            load, route = load + exact(inst.demand[row]), route + [row]


def solution_in_file_ids(inst: FileInstance, actions) -> list:
    """TSP: the tour as the file's node ids; CVRP: the routes, each a list of customer ids."""
    if inst.problem == "tsp":
        return [inst.node_ids[int(r)] for r in actions]
    return [[inst.node_ids[r] for r in route] for route in sol_routes(inst, actions)]


# -- writers (round trips, and conversion between formats) ------------------------------------------


def _number(value: float) -> str:
    """An integer as an integer, anything else exactly (repr)."""
    return str(int(value)) if float(value).is_integer() else repr(float(value))


def write_tsplib(path: str, inst: FileInstance) -> None:
    """.tsp for TSP, .vrp for CVRP; float coordinates written exactly (repr)."""
    kind = "TSP" if inst.problem == "tsp" else "CVRP"
    if inst.distance not in DISTANCES:  # TSPLIB rounds every edge: unit-square costs would become 0 or 1
        raise ValueError(
            f"{inst.name}: distance {inst.distance!r} has no TSPLIB form (EUC_2D rounds each edge): write .pkl "
            "or .npz, or scale the coordinates and pass inst._replace(distance='EUC_2D')"
        )
    distance = inst.distance
    lines = [
        f"NAME : {inst.name}",
        f"TYPE : {kind}",
        f"DIMENSION : {len(inst.coords)}",
        f"EDGE_WEIGHT_TYPE : {distance}",
    ]
    if kind == "CVRP":
        lines.append(f"CAPACITY : {_number(inst.capacity)}")
    lines.append("NODE_COORD_SECTION")
    lines += [f"{node} {x!r} {y!r}" for node, (x, y) in zip(inst.node_ids, inst.coords.tolist())]
    if kind == "CVRP":
        lines.append("DEMAND_SECTION")
        lines += [f"{node} {_number(d)}" for node, d in zip(inst.node_ids, inst.demand.tolist())]
        lines += ["DEPOT_SECTION", f"{inst.node_ids[0]}", "-1"]
    with open(path, "w") as f:
        f.write("\n".join(lines + ["EOF"]) + "\n")


def write_pickle(path: str, instances: list) -> None:
    """Kool's format: plain lists (and tuples for CVRP)."""
    if instances[0].problem == "tsp":
        data = [inst.coords.tolist() for inst in instances]
    else:
        data = [
            (inst.coords[0].tolist(), inst.coords[1:].tolist(), inst.demand[1:].tolist(), inst.capacity)
            for inst in instances
        ]
    with open(path, "wb") as f:
        pickle.dump(data, f)


def write_npz(path: str, instances: list) -> None:
    """RL4CO's keys; instances of one size."""
    coords = np.stack([inst.coords for inst in instances])
    if instances[0].problem == "tsp":
        np.savez(path, locs=coords)
    else:
        demand = np.stack([inst.demand[1:] for inst in instances])
        capacity = np.array([inst.capacity for inst in instances])
        np.savez(path, depot=coords[:, 0], locs=coords[:, 1:], demand=demand, capacity=capacity)


# -- solution files: TSPLIB .tour, CVRPLIB .sol ------------------------------------------------------


def write_tour(path: str, name: str, tour: list, comment: Optional[str] = None) -> None:
    """A TSPLIB tour file: the tour as the file's node ids, closed by -1."""
    lines = [f"NAME : {name}"] + ([f"COMMENT : {comment}"] if comment else [])
    lines += ["TYPE : TOUR", f"DIMENSION : {len(tour)}", "TOUR_SECTION", *map(str, tour), "-1", "EOF"]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def read_tour(path: str) -> list:
    """The node ids of a TSPLIB tour file's TOUR_SECTION (up to -1)."""
    ids, in_section = [], False
    with open(path, encoding="utf-8-sig") as f:
        for number, line in enumerate(f, 1):
            line = line.strip()
            if line == "TOUR_SECTION":
                in_section = True
            elif in_section and line and line != "EOF":
                for token in line.split():
                    try:
                        node = int(token)
                    except ValueError:
                        raise InstanceError(
                            f"{path}:{number}: expected node ids in TOUR_SECTION, got {line!r}"
                        ) from None
                    if node == -1:
                        return ids
                    ids.append(node)
    if not ids:
        raise InstanceError(f"{path}: no TOUR_SECTION with node ids")
    return ids


def sol_routes(inst: FileInstance, actions) -> list:
    """A CVRP solution (row indices, 0 = the depot) as CVRPLIB .sol numbers: the depot is 0 and the
    customers 1..n in the file's order (for a CVRPLIB file whose depot is node 1: node id - 1)."""
    routes, route = [], []
    for row in [int(a) for a in actions] + [0]:
        if row == 0:
            if route:
                routes.append(route)
            route = []
        else:
            route.append(row)
    return routes


def write_sol(path: str, routes: list, cost) -> None:
    """A CVRPLIB solution file: "Route #i: c1 c2 ..." per route, then "Cost C"."""
    lines = [f"Route #{i}: {' '.join(map(str, route))}" for i, route in enumerate(routes, 1)]
    with open(path, "w") as f:
        f.write("\n".join(lines + [f"Cost {_number(cost)}"]) + "\n")


def read_sol(path: str) -> tuple:
    """(routes as lists of .sol customer numbers, cost) of a CVRPLIB solution file."""
    routes, cost = [], None
    with open(path, encoding="utf-8-sig") as f:
        for number, line in enumerate(f, 1):
            try:
                if line.startswith("Route"):
                    routes.append([int(t) for t in line.split(":", 1)[1].split()])
                elif line.lower().startswith("cost"):
                    value = float(line.split()[1])
                    cost = int(value) if value.is_integer() else value
            except (ValueError, IndexError):
                raise InstanceError(
                    f"{path}:{number}: expected 'Route #i: c1 c2 ...' or 'Cost C', got {line.strip()!r}"
                ) from None
    if not routes:
        raise InstanceError(f"{path}: no 'Route #i:' lines")
    return routes, cost


def sol_actions(routes: list) -> list:
    """.sol routes (customer numbers = rows) -> the action sequence of `file_cost` and `check_routes`."""
    return [r for route in routes for r in route + [0]]
