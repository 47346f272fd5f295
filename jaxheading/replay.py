"""`jaxheading replay`: run an exported bundle over a recorded ROS1 or ROS2 bag.

    replay(bag, bundle, out, scan_topic="/scan", image_topic="/camera/image_raw",
           clockwise=False) -> list of rows

The bag is read with `rosbags` (`AnyReader`: a ROS1 `.bag` file or a ROS2 bag directory),
each message on the bundle's sensor topic (LaserScan for lidar; Image or CompressedImage
for the camera methods) goes through `jaxheading.runtime.HeadingRuntime`, and OUT gets

    yaw_rates.csv   time (s since the bag's first message), stamp (the header's, s), topic,
                    yaw_rate (rad/s, REP-103), valid, sx (px, camera), heading (rad, lidar)
    yaw_rates.png   the yaw-rate command over time, as the paper's Figs. 8, 10, 12, 13

No JAX: the runtime is NumPy; rosbags and matplotlib are imported when needed.
"""

from __future__ import annotations

from contextlib import closing
from pathlib import Path

from jaxheading.output import save_figure, write_csv
from jaxheading.runtime import HeadingRuntime

__all__ = ["ReplayError", "replay", "CSV_COLUMNS"]

CSV_COLUMNS = ("time", "stamp", "topic", "yaw_rate", "valid", "sx", "heading")
SCAN_TYPES = ("sensor_msgs/msg/LaserScan",)  # rosbags spells ROS1 types this way too
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


class ReplayError(ValueError):
    """A bag, topic or message that cannot be replayed; one line, naming it."""


def _reader(bag: Path):
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise ReplayError("replay needs rosbags: pip install 'jaxheading[ros]'") from None
    if bag.is_file() and bag.suffix in (".db3", ".mcap") and (bag.parent /
                                                              "metadata.yaml").is_file():
        bag = bag.parent  # a ROS2 bag is its directory
    if not bag.exists():
        raise ReplayError(f"{bag}: no such bag (a ROS1 .bag file or a ROS2 bag directory)")
    if bag.is_dir() and not (bag / "metadata.yaml").is_file():
        raise ReplayError(f"{bag}: a folder without metadata.yaml is no ROS2 bag")
    # ROS2 bags before Iron carry no message definitions; sensor_msgs has not changed since.
    try:  # the constructor already refuses an unknown suffix (a .png): the same one line
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as err:  # rosbags raises its own errors, and some of Python's
        raise ReplayError(f"{bag}: not a readable ROS1 .bag or ROS2 bag "
                          f"({type(err).__name__}: {str(err).splitlines()[0][:200]})") from None
    return reader


def _stamp(msg) -> float | None:
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return None
    return stamp.sec + stamp.nanosec / 1e9


def _connections(reader, bag: Path, topic: str, types: tuple) -> list:
    found = [c for c in reader.connections if c.topic == topic]
    if not found:
        have = ", ".join(sorted(f"{c.topic} ({c.msgtype})" for c in reader.connections))
        raise ReplayError(f"{bag}: no topic {topic}; the bag has {have or 'no topics'}")
    wrong = [c.msgtype for c in found if c.msgtype not in types]
    if wrong:
        raise ReplayError(f"{bag}: topic {topic} carries {wrong[0]}, expected "
                          f"{' or '.join(types)}")
    return found


def _step(runtime: HeadingRuntime, msg, clockwise: bool):
    if runtime.sensor == "lidar":
        return runtime.step_laserscan(msg, clockwise=clockwise)
    return runtime.step_image_msg(msg)


def replay(bag, bundle, out, scan_topic: str = "/scan",
           image_topic: str = "/camera/image_raw", clockwise: bool = False,
           progress=None) -> list[dict]:
    """Run `bundle` over `bag`'s sensor topic; write OUT/yaw_rates.csv and .png.

    Args:
      bag: a ROS1 `.bag` file or a ROS2 bag directory.
      bundle: a bundle directory (`jaxheading export`, `tune`, `sweep`).
      out: folder for the CSV and the plot.
      scan_topic, image_topic: the topic read for a lidar bundle / a camera bundle.
      clockwise: the scans' angles are clockwise (some RPLidar drivers).
      progress: optional callable, called with 1 per message.
    Returns:
      the CSV's rows as dicts (None for an empty cell).
    Raises:
      ReplayError (bag, topic, message), BundleError (bundle).
    """
    bag, out = Path(bag), Path(out)
    runtime = HeadingRuntime.from_bundle(bundle)
    lidar = runtime.sensor == "lidar"
    topic = scan_topic if lidar else image_topic
    rows = []
    reader = _reader(bag)
    try:
        with closing(reader):  # open already; closed on the way out
            connections = _connections(reader, bag, topic, SCAN_TYPES if lidar else IMAGE_TYPES)
            start = reader.start_time
            for connection, time_ns, raw in reader.messages(connections=connections):
                msg = reader.deserialize(raw, connection.msgtype)
                try:
                    result = _step(runtime, msg, clockwise)
                except (ValueError, TypeError) as err:  # the adapters' one-line refusals
                    raise ReplayError(f"{bag}: {topic} message at {time_ns} ns: {err}") \
                        from None
                rows.append({"time": (time_ns - start) / 1e9, "stamp": _stamp(msg),
                             "topic": topic, "yaw_rate": result.yaw_rate,
                             "valid": result.valid, "sx": result.sx,
                             "heading": result.heading})
                if progress is not None:
                    progress(1)
    except ReplayError:
        raise
    except (UnicodeDecodeError, EOFError, OSError) as err:  # a truncated or corrupt bag
        raise ReplayError(f"{bag}: cannot read the bag ({err})") from None
    except Exception as err:  # rosbags' reader errors: a corrupt or unknown bag
        if type(err).__module__.startswith("rosbags"):
            raise ReplayError(f"{bag}: cannot read the bag ({err})") from None
        raise
    if not rows:
        raise ReplayError(f"{bag}: topic {topic} has no messages")
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "yaw_rates.csv", rows, CSV_COLUMNS)  # None: an empty cell
    plot_yaw_rates(out / "yaw_rates.png", rows, runtime.method, f"{bag.name}, {topic}")
    return rows


def plot_yaw_rates(path: Path, rows: list[dict], method: str, source: str) -> Path:
    """Yaw-rate command [rad/s] over time [s]; invalid estimates (rate 0) as grey crosses."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = [r["time"] for r in rows]
    rate = [r["yaw_rate"] for r in rows]
    bad = [(r["time"], r["yaw_rate"]) for r in rows if not r["valid"]]
    fig = Figure(figsize=(8.0, 3.4), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.axhline(0.0, color="0.5", lw=0.8, zorder=1)
    ax.plot(t, rate, "-", color="tab:blue", lw=1.6, zorder=3, label=r"$\dot\psi_d$",
            marker="." if len(t) < 200 else None)  # short bags: show each message
    if bad:
        ax.plot(*zip(*bad, strict=True), "x", color="0.4", ms=5, zorder=4,
                label="not valid (command 0)")
    limit = 1.15 * max(max(abs(v) for v in rate), 0.05)  # symmetric: left and right alike
    ax.set_ylim(-limit, limit)
    ax.set_xlim(min(t), max(max(t), min(t) + 1e-6))
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"$\dot\psi_d$ [rad/s]")
    ax.set_title(f"heading rate commands, method {method} ({source})", fontsize=11)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    return save_figure(fig, path, 100)
