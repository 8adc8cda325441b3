"""Model configurations of the reference HVAE: `paper`, `small` and `tiny`.

A config is a frozen dataclass; each field's comment is its documentation (docs/model.md
lists them). `paper` is the authors' `ov_bev256` configuration (docs/model.md, "Configs");
`small` is sized for the quickstart on a 2-core CPU; `tiny` is for tests.

Block strings follow VDVAE: the encoder string is a comma list of `NxK` (K residual blocks at
resolution N) and `NdF` (one block at resolution N followed by average pooling by F); the
decoder string of `NxK` and `NmR` (one block at resolution N that first adds the nearest-
neighbour upsampled decoder state of resolution R).

Which setting lives where: a config holds the model and its optimisation; the recipe's
`[train]` section says how long and how `train` runs (steps, minutes, DataLoader workers,
downsampling, log and checkpoint intervals). Two settings are in both, and the recipe wins
where it says: `[train] batch_size`, when set, replaces `batch_size`; the CLI's
`--steps`/`--minutes`, then `[train] steps`/`minutes`, then `iterations` say when to stop.
The checkpoint records the config as trained (its batch size after the recipe's); a resume
must match it in everything but `iterations`, `cpu_threads` and `notes`
(docs/model.md, "Configs and the recipe").
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field

from ..errors import BevbuildError

_ENC_TOKEN = re.compile(r"^(\d+)(?:x(\d+)|d(\d+))$")
_DEC_TOKEN = re.compile(r"^(\d+)(?:x(\d+)|m(\d+))$")


@dataclass(frozen=True)
class EncoderLayer:
    res: int  # resolution the block runs at
    down: int | None  # average-pool factor after the block, or None


@dataclass(frozen=True)
class DecoderLayer:
    res: int  # resolution the block runs at
    mixin: int | None  # resolution whose state is upsampled and added first, or None


def parse_encoder(spec: str) -> list[EncoderLayer]:
    """`256x3,256d2,128x8` -> one EncoderLayer per block."""
    layers: list[EncoderLayer] = []
    for token in _tokens(spec):
        m = _ENC_TOKEN.match(token)
        if not m:
            raise ValueError(f"bad encoder block {token!r} (expected NxK or NdF)")
        res = int(m[1])
        if m[2] is not None:
            layers += [EncoderLayer(res, None)] * int(m[2])
        else:
            down = int(m[3])
            if down < 2 or res % down:
                raise ValueError(f"bad downsampling {token!r}: factor must divide {res}")
            layers.append(EncoderLayer(res, down))
    return layers


def parse_decoder(spec: str) -> list[DecoderLayer]:
    """`1x2,4m1,4x3` -> one DecoderLayer per block."""
    layers: list[DecoderLayer] = []
    for token in _tokens(spec):
        m = _DEC_TOKEN.match(token)
        if not m:
            raise ValueError(f"bad decoder block {token!r} (expected NxK or NmR)")
        res = int(m[1])
        if m[2] is not None:
            layers += [DecoderLayer(res, None)] * int(m[2])
        else:
            mixin = int(m[3])
            if mixin >= res or res % mixin:
                raise ValueError(f"bad upsampling {token!r}: {mixin} must divide {res}")
            layers.append(DecoderLayer(res, mixin))
    return layers


def parse_widths(spec: str, default: int) -> dict[int, int]:
    """`256:256,4:512` -> {256: 256, 4: 512}; resolutions not listed use `default`."""
    widths: dict[int, int] = {}
    for token in _tokens(spec):
        res, sep, width = token.partition(":")
        if not sep or not res.isdigit() or not width.isdigit():
            raise ValueError(f"bad width {token!r} (expected RES:WIDTH)")
        widths[int(res)] = int(width)
    return _WidthMap(widths, default)


class _WidthMap(dict):
    def __init__(self, widths: dict[int, int], default: int):
        super().__init__(widths)
        self.default = default

    def __missing__(self, res: int) -> int:
        return self.default


def _tokens(spec: str) -> list[str]:
    return [t.strip() for t in spec.split(",") if t.strip()]


@dataclass(frozen=True)
class ModelConfig:
    name: str  # paper | small | tiny (or a custom name)
    # --- architecture (VDVAE with a posterior-matching encoder) ---
    image_size: int  # H = W of the maps the model reads and writes (after downsampling)
    dim: int  # D, the embedding dimension of input and output cells
    width: int  # default channel width of encoder and decoder
    custom_width: str = ""  # per-resolution widths, `RES:WIDTH,...`
    zdim: int = 16  # latent channels per decoder block
    bottleneck_multiple: float = 0.25  # a block's inner width = width * this
    no_bias_above: int = 256  # learned decoder biases at resolutions up to this
    enc_blocks: str = ""  # encoder block string (both encoders)
    dec_blocks: str = ""  # decoder block string
    condition_decoder: bool = False  # each decoder block adds a 1x1 map of Enc_phi(x) there
    condition_dropout: float = 0.0  # training maps whose conditioning is zeroed (0: always on)
    condition_max_res: int = 0  # conditioned decoder blocks only up to this resolution (0: all)
    region_dropout: float = 0.0  # chance each of a training map's sectors is blanked in x
    pm_stop_gradient: bool = False  # the posterior-matching KL trains the matching side only
    # --- optimisation ---
    batch_size: int = 2  # maps a step, all processes; [train] batch_size, when set, replaces it
    lr: float = 1.5e-4  # AdamW learning rate after warm-up
    weight_decay: float = 0.01  # AdamW decoupled weight decay
    adam_betas: tuple[float, float] = (0.9, 0.9)
    warmup_iters: int = 100  # linear learning-rate warm-up
    ema_rate: float = 0.999  # EMA of the weights used for sampling
    grad_clip: float = 130.0  # gradient-norm clip
    skip_threshold: float = 180.0  # skip the update when the gradient norm is >= this
    kl_warmup_iters: int = 0  # KL weight rises linearly from 0 to 1 over this many steps
    free_bits: float = 0.0  # nats per block and map of prior KL left unpenalised
    class_balance: float = 0.0  # cosine term's cells weighted by class frequency^-this (0: paper)
    iterations: int = 180_000  # steps when neither --steps/--minutes nor [train] steps/minutes say
    cpu_threads: int = 0  # torch threads training on a CPU (0: torch's default); only set here
    notes: str = field(default="", compare=False)  # where the values come from

    def __post_init__(self):
        # Validate eagerly so a bad custom config fails where it is made.
        try:
            self.check()
        except ValueError as exc:
            raise BevbuildError(f"model config {self.name!r}: {exc}") from None

    # Parsed forms -----------------------------------------------------------------------
    @property
    def encoder_layers(self) -> list[EncoderLayer]:
        return parse_encoder(self.enc_blocks)

    @property
    def decoder_layers(self) -> list[DecoderLayer]:
        return parse_decoder(self.dec_blocks)

    @property
    def widths(self) -> dict[int, int]:
        return parse_widths(self.custom_width, self.width)

    @property
    def num_latent_blocks(self) -> int:
        return len(self.decoder_layers)

    def check(self) -> None:
        enc, dec = self.encoder_layers, self.decoder_layers
        if not enc or not dec:
            raise ValueError("empty encoder or decoder block string")
        res = self.image_size
        for layer in enc:
            if layer.res != res:
                raise ValueError(f"encoder block at {layer.res} where the map is {res}")
            if layer.down:
                res //= layer.down
        enc_res = {self.image_size} | {layer.res for layer in enc}
        enc_res |= {layer.res // layer.down for layer in enc if layer.down}
        seen: set[int] = set()
        for layer in dec:
            if layer.res not in enc_res:
                raise ValueError(f"decoder block at {layer.res}: no encoder output there")
            if layer.mixin is not None and layer.mixin not in seen:
                raise ValueError(f"decoder block {layer.res}m{layer.mixin} before {layer.mixin}")
            seen.add(layer.res)
        if dec[-1].res != self.image_size:
            raise ValueError(f"decoder ends at {dec[-1].res}, not the image size")
        if not 0.0 <= self.condition_dropout < 1.0:
            raise ValueError("condition_dropout must be in [0, 1)")
        if self.condition_dropout and not self.condition_decoder:
            raise ValueError("condition_dropout needs condition_decoder")
        if not 0.0 <= self.region_dropout < 1.0:
            raise ValueError("region_dropout must be in [0, 1)")
        if self.skip_threshold <= self.grad_clip:
            raise ValueError("skip_threshold must be above grad_clip")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["adam_betas"] = list(self.adam_betas)
        return d

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise BevbuildError(f"unknown model config keys {sorted(unknown)}")
        data = dict(data)
        if "adam_betas" in data:
            data["adam_betas"] = tuple(data["adam_betas"])
        return cls(**data)

    def replace(self, **changes) -> ModelConfig:
        return dataclasses.replace(self, **changes)


# The authors' ov_bev256 configuration (docs/model.md, "Configs").
PAPER = ModelConfig(
    name="paper",
    image_size=256,
    dim=768,
    width=256,
    custom_width="256:256,128:256,64:256,32:256,16:256,8:256,4:512,1:512",
    zdim=16,
    bottleneck_multiple=0.25,
    no_bias_above=256,
    enc_blocks="256x3,256d2,128x8,128d2,64x12,64d2,32x17,32d2,16x7,16d2,8x5,8d2,4x5,4d4,1x4",
    dec_blocks="1x2,4m1,4x3,8m4,8x4,16m8,16x9,32m16,32x21,64m32,64x13,128m64,128x7,256m128",
    batch_size=2,
    lr=1.5e-4,
    weight_decay=0.01,
    adam_betas=(0.9, 0.9),
    warmup_iters=100,
    ema_rate=0.999,
    grad_clip=130.0,
    skip_threshold=180.0,
    iterations=180_000,
    notes="ov_bev256: 180k iterations, 4 days on 6 A6000 (batch 2 per GPU)",
)

# The quickstart model: 128x128 maps of the grid's own 0.5 m cells ([train] downsample = 1),
# D = 384, sized to learn something real within `make demo`'s training on a 2-core CPU
# (docs/model.md, "Why `small` is sized as it is"): many small steps, free bits that keep the
# latents in use early, and one narrow block each side at 128 for the thin classes (kerbs,
# road markings) that 1 m cells lose.
SMALL = PAPER.replace(  # what differs from `paper`
    name="small",
    image_size=128,
    dim=384,
    width=48,
    custom_width="128:16,64:32,32:48,16:64,8:64,4:64,1:64",
    zdim=8,
    bottleneck_multiple=0.5,
    no_bias_above=64,
    enc_blocks="128d2,64x1,64d2,32x2,32d2,16x3,16d2,8x3,8d2,4x2,4d4,1x2",
    dec_blocks="1x1,4m1,4x2,8m4,8x3,16m8,16x3,32m16,32x2,64m32,128m64",
    lr=2e-3,
    warmup_iters=50,
    ema_rate=0.99,
    grad_clip=5.0,  # above the gradient norms this model logs (docs/model.md, "Configs")
    skip_threshold=50.0,  # catches explosions only; a lower one could stall training
    free_bits=16.0,
    class_balance=1.0,  # else vegetation and road marking are never drawn (docs/model.md)
    condition_decoder=True,  # the decoder reads x, so the draws keep what x shows (Ablations)
    pm_stop_gradient=True,  # else the oracle is pulled to what x predicts; runs then diverge
    iterations=3000,
    cpu_threads=1,  # the second core is the DataLoader's; a second thread gains nothing
    notes="sized for `make demo` on 2 CPU cores",
)

# Tests: 16x16 maps, a handful of blocks, D = 384 (the shipped MiniLM embeddings).
TINY = PAPER.replace(  # what differs from `paper`
    name="tiny",
    image_size=16,
    dim=384,
    width=16,
    custom_width="",
    zdim=4,
    bottleneck_multiple=0.5,
    no_bias_above=16,
    enc_blocks="16x1,16d2,8x1,8d2,4x1,4d4,1x1",
    dec_blocks="1x1,4m1,4x1,8m4,8x1,16m8",
    batch_size=4,
    lr=3e-3,
    weight_decay=0.0,
    warmup_iters=5,
    ema_rate=0.9,
    grad_clip=20.0,
    skip_threshold=200.0,
    iterations=200,
    cpu_threads=1,
    notes="for tests",
)

CONFIGS: dict[str, ModelConfig] = {c.name: c for c in (PAPER, SMALL, TINY)}


def get_config(name: str) -> ModelConfig:
    """A shipped config by name; a BevbuildError naming the choices otherwise."""
    try:
        return CONFIGS[name]
    except KeyError:
        raise BevbuildError(f"unknown model config (choices: {', '.join(CONFIGS)})", name) from None
