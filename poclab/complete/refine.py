"""AutoDecoder refinement: optimize a shape's tile codes through the frozen P-VAE decoder (paper section 4.2).

The P-VAE encoder gives each tile a code in one pass. The AutoDecoder technique (DeepSDF) asks for the code that the
*decoder* turns into the best tile: starting from the encoder mean z plus Gaussian noise, Adam minimizes the L1
error between the decoded tile and the given one, with every weight of the P-VAE frozen. The paper (section 4.2)
reports about 0.04 s for the encoder vs 25 s for the refinement per object on a GPU, and HD 0.026 -> 0.024 over
ShapeNet; its settings (200 Adam steps per patch, the start's noise) are in appendix E.2.

Conventions:

- Tiles are tile-normalized SDFs (cube units divided by the tile side 2p/N, ``docs/conventions.md``), [T, p, p, p]
  in token order; the error of a tile is the mean over its p^3 samples of ``|decode(code) - clip(tile)|`` in these
  units, with :meth:`~poclab.models.pvae.PVAE.clip` applied to the target exactly as in P-VAE training.
- ``noise`` is the standard deviation of the start's perturbation, drawn from a ``torch.Generator``. The paper
  (appendix E.2) writes N(0, 1e-2) and is read here as a standard deviation of 1e-2; in its own N(mu, sigma^2)
  notation that would be a variance, a standard deviation of 0.1 (``--noise 0.1``). The generator is seeded with
  ``seed``: the same seed gives the same codes, bit for bit.
- All tiles of a shape are optimized in one batch. The decoder runs in eval mode (BatchNorm uses its running
  statistics), so tiles do not interact; the loss is the *sum* of the per-tile errors, so the gradient each code
  gets is the gradient of its own tile's error, and Adam (element-wise) moves it exactly as if that tile were
  refined alone.
- Codes are tokens [T, D] (D = C * 8, :func:`~poclab.models.pvae.tokens_from_latents`), like ``encode_tiles``.
"""

from __future__ import annotations

import time
from dataclasses import InitVar, dataclass

import numpy as np
import torch
from tqdm.auto import tqdm

from poclab.errors import CheckpointError, ConfigError, ResolutionError, SDFError
from poclab.geometry.metrics import MetricConfig, compute_metrics
from poclab.geometry.surface_sampling import DEFAULT_POINTS
from poclab.geometry.tile_sampling import normalize_grid_tiles
from poclab.geometry.tiles import grid_to_tiles
from poclab.models.grid_codes import decode_grid
from poclab.models.pvae import PVAE, tokens_from_latents
from poclab.complete.shape_input import check_grid, surface_mesh

RECON_METRICS = ("iou", "f1", "cd", "hd")
MAX_LR = 10.0  # bounds of RefineSettings (see there)
MAX_NOISE = 1e3


@dataclass(frozen=True)
class RefineSettings:
    """How codes are refined: Adam ``steps`` at learning rate ``lr`` from the encoder mean plus ``noise`` (std)
    drawn with ``seed``; the codes are recorded in the history every ``record_every`` steps.

    ``flag_prefix`` only words the errors: the caller's command-line settings are ``<prefix>steps``, ``<prefix>lr``
    and ``<prefix>noise`` (``--`` for ``poclab refine``, ``--set refine_`` for ``poclab train slt``). It is no field,
    so the settings a run records and the cache keys (``asdict``) stay what they were.
    """

    steps: int = 200
    lr: float = 5e-3
    noise: float = 1e-2
    seed: int = 0
    record_every: int = 1
    flag_prefix: InitVar[str] = "--"

    def __post_init__(self, flag_prefix: str) -> None:
        if not isinstance(self.steps, int) or self.steps <= 0:
            raise ConfigError(f"refinement needs a positive number of steps, got {self.steps!r}; "
                              f"e.g. {_flag(flag_prefix, 'steps', '200')}")
        # The bounds also refuse NaN and inf. Far larger rates overflow Adam's float32 step; rates that work are
        # 5e-3 (the default; the paper gives none) to 5e-2, so 10 leaves room to experiment. Codes are O(1), and so
        # is any useful noise.
        if not 0 < self.lr <= MAX_LR:
            raise ConfigError(f"the refinement learning rate must be in (0, {MAX_LR:g}], got {self.lr!r}; "
                              f"e.g. {_flag(flag_prefix, 'lr', '5e-3')}")
        if not 0 <= self.noise <= MAX_NOISE:
            raise ConfigError(f"the start noise must be a standard deviation in [0, {MAX_NOISE:g}], got "
                              f"{self.noise!r}; e.g. {_flag(flag_prefix, 'noise', '1e-2')}")
        if self.record_every <= 0:
            raise ConfigError(f"record_every must be positive, got {self.record_every!r}")


def _flag(prefix: str, name: str, value: str) -> str:
    """A command-line example: ``--steps 200``, or ``--set refine_steps=200`` for a ``--set`` prefix."""
    return f"{prefix}{name}={value}" if prefix.startswith("--set") else f"{prefix}{name} {value}"


@dataclass(frozen=True)
class RefinementHistory:
    """Per-step record of one refinement, for plots and a slider over the optimization.

    Attributes:
        steps: (K,) int, the optimizer steps at which ``codes`` were recorded: 0 (the noisy start), every
            ``record_every``-th step and always the last one.
        codes: [K, T, D] float32 tokens at those steps.
        tile_errors: (S + 1, T) float32, row s = each tile's mean L1 error after s steps (tile-normalized units).
    """

    steps: np.ndarray
    codes: torch.Tensor
    tile_errors: np.ndarray

    @property
    def errors(self) -> np.ndarray:
        """(S + 1,) mean L1 error over all tiles after 0, 1, ..., S steps."""
        return self.tile_errors.mean(axis=1)

    def codes_at(self, step: int) -> torch.Tensor:
        """[T, D] codes of the last recorded step <= ``step`` (so a slider over 0..S always lands on codes)."""
        index = int(np.searchsorted(self.steps, int(step), side="right")) - 1
        return self.codes[max(index, 0)]


@dataclass(frozen=True)
class RefinementResult:
    """Refined codes of one shape next to the encoder's.

    Attributes:
        codes: [T, D] refined tokens (the codes after the last step).
        encoder_codes: [T, D] encoder means (the single-pass codes the refinement starts from).
        encoder_tile_errors: (T,) mean L1 error of each tile decoded from its encoder mean.
        history: the per-step record (:class:`RefinementHistory`).
        timings: milliseconds: ``encode`` (the encoder's single pass over all tiles), ``refine`` (all steps),
            ``per_step``.
    """

    codes: torch.Tensor
    encoder_codes: torch.Tensor
    encoder_tile_errors: np.ndarray
    history: RefinementHistory
    timings: dict[str, float]

    @property
    def encoder_error(self) -> float:
        """Mean L1 error over all tiles of the encoder means."""
        return float(self.encoder_tile_errors.mean())

    @property
    def refined_error(self) -> float:
        """Mean L1 error over all tiles of the refined codes."""
        return float(self.history.tile_errors[-1].mean())


def refine_codes(
    pvae: PVAE,
    sdf_or_tiles: np.ndarray | torch.Tensor,
    steps: int = 200,
    lr: float = 5e-3,
    noise: float = 1e-2,
    seed: int = 0,
    *,
    resolution: int | None = None,
    record_every: int = 1,
    progress: bool = False,
) -> RefinementResult:
    """Refine every tile code of one shape with the AutoDecoder technique (see the module docstring).

    Args:
        pvae: the trained P-VAE; its weights are not changed (nor their ``requires_grad`` flags, nor its mode).
        sdf_or_tiles: an (N, N, N) SDF in cube units (then ``resolution`` = the model's N is required), or
            tile-normalized tiles [T, p, p, p] in token order.
        steps, lr, noise, seed, record_every: see :class:`RefineSettings`.

    Raises:
        ConfigError: steps <= 0 or another bad setting. ResolutionError: the grid or tiles do not fit the model.
        SDFError: the input holds NaN or infinite values.
    """
    settings = RefineSettings(steps, lr, noise, seed, record_every)
    tiles = shape_tiles(pvae, sdf_or_tiles, resolution)
    device = next(pvae.parameters()).device
    tiles = tiles.to(device)[:, None]  # [T, 1, p, p, p]
    with _frozen(pvae):
        t0 = time.perf_counter()
        with torch.no_grad():
            start = pvae.encode(tiles).mode()  # [T, C, 2, 2, 2]
        t1 = time.perf_counter()
        target = pvae.clip(tiles)
        with torch.no_grad():
            encoder_errors = _tile_errors(pvae.decode(start), target)
        if not torch.isfinite(encoder_errors).all():  # the input was checked to be finite: the weights are not
            raise CheckpointError("the P-VAE decodes its own codes of this shape to NaN or infinite values: its "
                                  "checkpoint is damaged or its training diverged; use other weights (--vae)")
        generator = torch.Generator().manual_seed(settings.seed)
        codes = start + settings.noise * torch.randn(start.shape, generator=generator).to(device)
        codes.requires_grad_(True)
        optimizer = torch.optim.Adam([codes], lr=settings.lr)
        errors, recorded, history = [], [], []
        t2 = time.perf_counter()
        bar = tqdm(total=settings.steps, desc="refine codes", unit="step", disable=not progress)  # Adam steps
        for step in range(settings.steps + 1):  # the last pass only measures the final codes
            last = step == settings.steps
            with torch.set_grad_enabled(not last):
                per_tile = _tile_errors(pvae.decode(codes), target)  # [T]
            errors.append(per_tile.detach().cpu())
            if step % settings.record_every == 0 or last:
                recorded.append(step)
                history.append(tokens_from_latents(codes.detach()).cpu().clone())
            if last:
                break
            # the gradient of the codes alone: the frozen weights get none, and no .grad is left on them
            (codes.grad,) = torch.autograd.grad(per_tile.sum(), codes)
            optimizer.step()
            bar.update()
        bar.close()
        t3 = time.perf_counter()
    timings = {
        "encode": _ms(t1 - t0),
        "refine": _ms(t3 - t2),
        "per_step": _ms((t3 - t2) / settings.steps),
    }
    record = RefinementHistory(np.asarray(recorded), torch.stack(history), torch.stack(errors).numpy())
    return RefinementResult(
        codes=history[-1], encoder_codes=tokens_from_latents(start).cpu(),
        encoder_tile_errors=encoder_errors.cpu().numpy(), history=record, timings=timings,
    )


def shape_tiles(pvae: PVAE, sdf_or_tiles: np.ndarray | torch.Tensor, resolution: int | None = None) -> torch.Tensor:
    """The tile-normalized tiles [T, p, p, p] float32 of an (N, N, N) grid (cube units) or of tiles as given."""
    values = sdf_or_tiles.detach().cpu().numpy() if torch.is_tensor(sdf_or_tiles) else np.asarray(sdf_or_tiles)
    p = pvae.config.tile_size
    if values.ndim == 3:
        if resolution is None:
            raise ResolutionError("an SDF grid needs the model's resolution N (resolution=N) to be cut into tiles")
        grid = check_grid(values, resolution)
        values = normalize_grid_tiles(grid_to_tiles(grid, p), resolution)
    elif values.ndim != 4 or values.shape[1:] != (p, p, p) or len(values) == 0:
        raise ResolutionError(
            f"expected an (N, N, N) SDF grid or tiles [T, {p}, {p}, {p}] for this P-VAE, got shape {values.shape}"
        )
    if not np.isfinite(values).all():
        raise SDFError("the SDF holds NaN or infinite values; recompute it from a valid mesh")
    return torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32))


def reconstruction_metrics(
    pvae: PVAE, sdf: np.ndarray, result: RefinementResult, resolution: int, points: int = DEFAULT_POINTS, seed: int = 0
) -> dict[str, dict[str, float | None]]:
    """The paper's P-VAE metrics (IoU, F1, CD, HD; its Table 4) and the mean L1 of the encoder's and the refined codes.

    -> ``{"encoder": {...}, "refined": {...}}``; each holds ``iou``, ``f1``, ``cd``, ``hd`` (units of
    :func:`~poclab.geometry.metrics.compute_metrics`) and ``l1`` (tile-normalized units) against ``sdf``.
    """
    gt = check_grid(sdf, resolution)
    gt_mesh = surface_mesh(gt)
    config = MetricConfig(points=points, seed=seed)
    report = {}
    for name, tokens, l1 in (("encoder", result.encoder_codes, result.encoder_error),
                             ("refined", result.codes, result.refined_error)):
        grid = decode_grid(pvae, tokens, resolution)
        metrics = compute_metrics(surface_mesh(grid), gt_mesh, None, grid, gt, config)
        report[name] = {m: metrics[m] for m in RECON_METRICS} | {"l1": l1}
    return report


def _tile_errors(decoded: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """[T, 1, p, p, p] decoded and target tiles -> (T,) mean absolute error per tile."""
    return (decoded - target).abs().flatten(start_dim=1).mean(dim=1)


class _frozen:
    """Context manager: eval mode and no parameter gradients for a module; restores both on exit."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.module = module

    def __enter__(self) -> None:
        self.was_training = self.module.training
        self.flags = [p.requires_grad for p in self.module.parameters()]
        self.module.eval()
        for parameter in self.module.parameters():
            parameter.requires_grad_(False)

    def __exit__(self, *exc) -> None:
        self.module.train(self.was_training)
        for parameter, flag in zip(self.module.parameters(), self.flags):
            parameter.requires_grad_(flag)


def _ms(seconds: float) -> float:
    return round(1000.0 * seconds, 3)

