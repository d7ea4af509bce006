"""`python -m o2v_jax.analyze RUN_DIR [RUN_DIR ...]`: see what the options do.

Writes PNGs and one self-contained HTML page to RUN_DIR/analysis/ (the first run's, or --out):
learning curves of every run given (mean +- s.e. over runs and vmapped seeds, one line per
algorithm), and for the first run: option timelines of a few evaluation episodes, option
duration and usage over training, the embedding-perturbation heatmap (the authors' Figure 7),
a PCA of the option embeddings and of visited states coloured by option, and (MJX tasks) a GIF
of an evaluation episode tinted by the active option. Needs matplotlib (`pip install -e
'.[bench]'`); the GIF needs MuJoCo rendering (MUJOCO_GL=egl or osmesa when headless).
"""

import argparse
import base64
import html
import json
import os
import sys
from pathlib import Path

import numpy as np

# Headless machines have no X display: render through EGL unless told otherwise. MuJoCo reads
# this when first imported, which happens below this module's import.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

OFFSETS = (-6, -4, -2, 0, 2, 4, 6)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def read_metrics(run_dir) -> list[dict]:
    path = Path(run_dir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def label_of(run_dir) -> str:
    config = json.loads((Path(run_dir) / "config.json").read_text())
    return f"{config['algo']} ({config['env']})"


def learning_curves(run_dirs, out: Path) -> Path:
    """Mean +- s.e. of episode return over every seed of every run with the same label."""
    plt = _plt()
    groups: dict[str, list] = {}
    for run in run_dirs:
        records = read_metrics(run)
        steps = np.array([r["step"] for r in records], float)
        per_seed = np.array([[np.nan if v is None else v for v in r["episode_return_per_seed"]] for r in records])
        groups.setdefault(label_of(run), []).append((steps, per_seed))
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, curves in groups.items():
        grid = curves[0][0]
        ys = np.concatenate([np.stack([np.interp(grid, s, y[:, i]) for i in range(y.shape[1])], 1)
                             for s, y in curves], axis=1)  # [steps, runs * seeds]
        mean = np.nanmean(ys, 1)
        n = np.sum(np.isfinite(ys), 1)
        se = np.nanstd(ys, 1) / np.sqrt(np.maximum(n, 1))
        ax.plot(grid, mean, label=f"{label}, n={ys.shape[1]}")
        ax.fill_between(grid, mean - se, mean + se, alpha=0.25)
    ax.set(xlabel="env steps", ylabel="episode return", title="Learning curves (mean +- s.e.)")
    ax.legend()
    fig.tight_layout()
    path = out / "learning_curves.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def duration_and_usage(run_dir, out: Path) -> Path | None:
    records = read_metrics(run_dir)
    if "option_duration" not in records[-1]:
        return None
    plt = _plt()
    steps = [r["step"] for r in records]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    a.plot(steps, [r["option_duration"] for r in records], color="tab:blue")
    a.set(xlabel="env steps", ylabel="mean option duration (steps)", title="Option duration and return")
    twin = a.twinx()
    twin.plot(steps, [np.nan if r["episode_return"] is None else r["episode_return"] for r in records],
              color="tab:orange")
    twin.set_ylabel("episode return", color="tab:orange")
    k = sum(1 for key in records[-1] if key.startswith("option_usage_"))
    usage = np.array([[r[f"option_usage_{i}"] for i in range(k)] for r in records])
    b.stackplot(steps, usage.T, labels=[f"option {i}" for i in range(k)])
    b.set(xlabel="env steps", ylabel="fraction of steps", title="Option usage", ylim=(0, 1))
    b.legend(loc="upper left", fontsize="small")
    fig.tight_layout()
    path = out / "option_duration_usage.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def replay(run, episodes: int, deterministic: bool, seed: int = 0) -> dict:
    """Record `episodes` evaluation episodes of seed 0 of a loaded run (numpy, [T, N, ...])."""
    import jax

    from o2v_jax.evaluate import episode_rollout

    rollout = jax.jit(episode_rollout(run.trainer, episodes, deterministic, record=True))
    returns, lengths, _, trace = rollout(*run.seed(0), jax.random.PRNGKey(seed))
    trace = jax.device_get(trace)
    trace["returns"], trace["lengths"] = np.asarray(returns), np.asarray(lengths)
    return trace


def option_timeline(trace: dict, num_options: int, out: Path) -> Path:
    plt = _plt()
    options = np.where(trace["alive"].T > 0, trace["option"].T, -1).astype(float)  # [N, T]
    options[options < 0] = np.nan
    fig, ax = plt.subplots(figsize=(10, 0.5 + 0.45 * options.shape[0]))
    cmap = plt.get_cmap("tab10", num_options)
    im = ax.imshow(options, aspect="auto", interpolation="nearest", cmap=cmap, vmin=-0.5, vmax=num_options - 0.5)
    ax.set(xlabel="step", ylabel="episode", title="Active option per step (blank: episode over)")
    ax.set_yticks(range(options.shape[0]))
    fig.colorbar(im, ax=ax, ticks=range(num_options), label="option")
    fig.tight_layout()
    path = out / "option_timeline.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def perturbation(run, obs: np.ndarray, option: int, top: int = 4) -> dict:
    """Decoded action means when one dimension of option `option`'s embedding is shifted by
    each of OFFSETS at a fixed (normalised) state; the `top` dimensions that move the action
    most. Returns {"dims": [top], "means": [top, offsets, act]}."""
    import jax.numpy as jnp

    net = run.trainer.agent.network
    params, stats = run.seed(0)
    x = run.trainer.normalize(stats, jnp.asarray(obs)[None])
    table = params["params"]["option_embeddings"]
    d = table.shape[1]
    shifted = table[option][None, None, :] + jnp.asarray(OFFSETS, jnp.float32)[None, :, None] * jnp.eye(d)[:, None, :]
    flat = shifted.reshape(-1, d)  # [d * offsets, d]
    mean, _ = net.apply(params, jnp.broadcast_to(x, (flat.shape[0], x.shape[1])), flat, method=net.decode)
    means = np.asarray(mean).reshape(d, len(OFFSETS), -1)
    spread = np.abs(means - means[:, OFFSETS.index(0)][:, None]).sum(axis=(1, 2))
    dims = np.argsort(-spread)[:top]
    return {"dims": dims, "means": means[dims]}


def perturbation_figure(result: dict, option: int, out: Path) -> Path:
    plt = _plt()
    dims, means = result["dims"], result["means"]
    fig, axes = plt.subplots(1, len(dims), figsize=(3.2 * len(dims), 3.6), squeeze=False)
    for i, (ax, dim, m) in enumerate(zip(axes[0], dims, means)):
        im = ax.imshow(m.T, aspect="auto", cmap="coolwarm", vmin=-1, vmax=1)
        ax.set(title=f"dim {dim}", xlabel="offset", ylabel="action (joint)" if i == 0 else None)
        ax.set_xticks(range(len(OFFSETS)), [str(o) for o in OFFSETS])
    fig.colorbar(im, ax=axes[0].tolist(), label="decoded action mean")
    fig.suptitle(f"Option {option}: one embedding dimension shifted, state fixed")
    path = out / "embedding_perturbation.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def pca(x: np.ndarray, k: int = 2) -> np.ndarray:
    x = x - x.mean(0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    return x @ vt[:k].T


def projections(run, trace: dict, out: Path) -> Path:
    plt = _plt()
    table = np.asarray(run.seed(0)[0]["params"]["option_embeddings"])
    alive = trace["alive"].reshape(-1) > 0
    states = trace["obs"].reshape(-1, trace["obs"].shape[-1])[alive]
    options = trace["option"].reshape(-1)[alive]
    k = table.shape[0]
    cmap = plt.get_cmap("tab10", k)
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    e = pca(table) if k > 2 else np.pad(table[:, :2], ((0, 0), (0, 0)))
    a.scatter(e[:, 0], e[:, 1], c=range(k), cmap=cmap, vmin=-0.5, vmax=k - 0.5, s=80)
    for i, (u, v) in enumerate(e[:, :2]):
        a.annotate(str(i), (u, v), textcoords="offset points", xytext=(5, 5))
    a.set(title="Option embeddings (PCA)", xlabel="PC 1", ylabel="PC 2")
    s = pca(states)
    b.scatter(s[:, 0], s[:, 1], c=options, cmap=cmap, vmin=-0.5, vmax=k - 0.5, s=4, alpha=0.6)
    b.set(title="Visited states (PCA), coloured by option", xlabel="PC 1", ylabel="PC 2")
    fig.tight_layout()
    path = out / "pca.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def render_gif(mj_model, qpos: np.ndarray, options: np.ndarray, num_options: int, path: Path,
               size: tuple[int, int] = (240, 320), fps: int = 30) -> int:
    """One frame per row of qpos [T, nq], tinted by the colour of options [T]; returns frames."""
    import mujoco
    from matplotlib import colormaps
    from PIL import Image, ImageDraw

    colors = (np.array(colormaps["tab10"].colors)[:, :3] * 255).astype(np.float32)
    data = mujoco.MjData(mj_model)
    frames = []
    with mujoco.Renderer(mj_model, height=size[0], width=size[1]) as renderer:
        for q, o in zip(qpos, options):
            data.qpos[:] = q
            mujoco.mj_forward(mj_model, data)
            # The model's first camera (Brax's MJX tasks define a tracking one), else the free view.
            renderer.update_scene(data, camera=0 if mj_model.ncam > 0 else -1)
            pixels = renderer.render().astype(np.float32)
            tinted = (0.75 * pixels + 0.25 * colors[int(o) % len(colors)]).astype(np.uint8)
            frame = Image.fromarray(tinted)
            ImageDraw.Draw(frame).text((8, 8), f"option {int(o)}", fill=(255, 255, 255))
            frames.append(frame)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return len(frames)


def write_html(out: Path, title: str, figures: list[tuple[str, Path]], notes: list[str]) -> Path:
    """One self-contained page: every image inlined as base64."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}img{max-width:100%}</style>",
             f"</head><body><h1>{html.escape(title)}</h1>"]
    parts += [f"<p>{html.escape(n)}</p>" for n in notes]
    for caption, path in figures:
        mime = "image/gif" if path.suffix == ".gif" else "image/png"
        data = base64.b64encode(path.read_bytes()).decode()
        parts.append(f"<h2>{html.escape(caption)}</h2><img alt='{path.name}' data-file='{path.name}' "
                     f"src='data:{mime};base64,{data}'>")
    parts.append("</body></html>")
    page = out / "index.html"
    page.write_text("\n".join(parts))
    return page


def analyze(run_dirs, out=None, episodes: int = 4, deterministic: bool = True, video: bool = True,
            video_steps: int = 300) -> dict:
    from o2v_jax.policy import load_run

    run_dirs = [Path(r) for r in run_dirs]
    out = Path(out) if out else run_dirs[0] / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    figures = [("Learning curves", learning_curves(run_dirs, out))]
    notes = [f"runs: {', '.join(str(r) for r in run_dirs)}"]
    run = load_run(run_dirs[0])
    agent = run.trainer.agent
    has_options = hasattr(agent, "num_options")
    trace = replay(run, episodes, deterministic)
    notes.append(f"{run.config.algo} on {run.config.env}, checkpoint step {run.step:,}: "
                 f"{episodes} {'deterministic' if deterministic else 'stochastic'} episodes, return "
                 f"{trace['returns'].mean():.2f} +- {trace['returns'].std():.2f}")
    result = {"out": out, "figures": {}, "trace": trace}
    if has_options:
        k = agent.num_options
        duration = duration_and_usage(run_dirs[0], out)
        if duration:
            figures.append(("Option duration and usage over training", duration))
        figures.append(("Option timeline", option_timeline(trace, k, out)))
        if run.config.algo == "o2v":
            option = int(np.bincount(trace["option"][trace["alive"] > 0], minlength=k).argmax())
            probe = perturbation(run, trace["obs"][0, 0], option)
            figures.append(("Embedding perturbation (Figure 7)", perturbation_figure(probe, option, out)))
            figures.append(("Embeddings and visited states", projections(run, trace, out)))
            result["perturbation"] = probe
    if video and "qpos" in trace:
        try:
            from o2v_jax.envs import make_env

            mj_model = make_env(run.config.env).sys.mj_model
            t = int(min(video_steps, trace["alive"][:, 0].sum()))
            options = trace["option"][:t, 0] if has_options else np.zeros(t, int)
            gif = out / "episode.gif"
            result["video_frames"] = render_gif(mj_model, trace["qpos"][:t, 0], options, max(1, getattr(agent, "num_options", 1)), gif)
            figures.append(("Episode 0, tinted by the active option", gif))
        except Exception as err:  # no GL context on this machine, most often
            notes.append(f"no video: {type(err).__name__}: {str(err).splitlines()[0][:200]} "
                         "(set MUJOCO_GL=egl or osmesa on a headless machine)")
    result["figures"] = {caption: path for caption, path in figures}
    result["html"] = write_html(out, f"o2v_jax analysis: {run_dirs[0].name}", figures, notes)
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m o2v_jax.analyze", description=__doc__.splitlines()[0])
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    p.add_argument("--out", default=None, help="output directory (default: FIRST_RUN/analysis)")
    p.add_argument("--episodes", type=int, default=4, help="evaluation episodes for the timeline")
    p.add_argument("--stochastic", action="store_true", help="sample options and actions (default: greedy)")
    p.add_argument("--no-video", action="store_true")
    args = p.parse_args(argv)
    from o2v_jax.xla_setup import run_envs, serialise_cpu_lapack_for

    serialise_cpu_lapack_for(run_envs(args.run_dirs))
    from o2v_jax.config import ConfigError

    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("error: analyze needs matplotlib: pip install -e '.[bench]'", file=sys.stderr)
        return 2
    for run in args.run_dirs:
        if not (Path(run) / "metrics.jsonl").is_file():
            print(f"error: {run!r} has no metrics.jsonl: not a run directory of o2v_jax.train", file=sys.stderr)
            return 2
    try:
        result = analyze(args.run_dirs, args.out, args.episodes, not args.stochastic, not args.no_video)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {result['html']} ({len(result['figures'])} figures)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
