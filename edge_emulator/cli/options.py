"""Option types declared once and shared by the commands (``Annotated`` typer options).

The adaptation settings (``--preset`` and every flag that overrides it) are one block,
:func:`adapt_settings` turns them into an :class:`AdaptConfig`.
"""

from __future__ import annotations

from enum import Enum
from typing import Annotated, Optional

import typer


class Preset(str, Enum):
    paper = "paper"
    dsan = "dsan"


class StepsPerEpoch(str, Enum):
    source = "source"
    max = "max"


class KDDirection(str, Enum):
    hinton = "hinton"
    paper = "paper"


PresetOpt = Annotated[Optional[Preset], typer.Option("--preset", help="Named settings: paper (Table II literally) or dsan (the DSAN reference's defaults); flags override it")]
LambdaUdaOpt = Annotated[Optional[float], typer.Option("--lambda-uda", help="lambda of L_1 (weight of LMMD in step 1)")]
BatchSizeOpt = Annotated[Optional[int], typer.Option("--batch-size", help="n_b: source and target samples per step")]
StepsOpt = Annotated[Optional[StepsPerEpoch], typer.Option("--steps-per-epoch", help="source: n_s // B steps an epoch; max: max(n_s, n_t) // B")]
ValFractionOpt = Annotated[Optional[float], typer.Option("--val-fraction", help="Share of the labeled source held out (source accuracy, validators); 0 = train on all")]
Lambda1Opt = Annotated[Optional[float], typer.Option("--lambda1", help="lambda_1 of L_2 (LMMD in step 2)")]
Lambda2Opt = Annotated[Optional[float], typer.Option("--lambda2", help="lambda_2 of L_2 (masked KD in step 2)")]
EpsilonOpt = Annotated[Optional[float], typer.Option("--epsilon", help="KD confidence mask threshold")]
LrOpt = Annotated[Optional[float], typer.Option("--lr", help="eta_0 of the compressors and decoder")]
EvalDrawsOpt = Annotated[Optional[int], typer.Option("--eval-draws", help="Reported accuracy = mean over N channel-noise draws")]
EpochsOpt = Annotated[Optional[int], typer.Option("--epochs", help="E, epochs of step 1 / source training")]
FinetuneEpochsOpt = Annotated[Optional[int], typer.Option("--finetune-epochs", help="E_f of step 2 (default 20 analog, 10 digital)")]
KDOpt = Annotated[Optional[KDDirection], typer.Option("--kd-direction", help="KD term: hinton (-sum p_tc log p_st) or paper (-sum p_st log p_tc)")]
SelectOpt = Annotated[Optional[str], typer.Option("--select", help="Label-free model selection: auto (= im), im, snd, dev, src-acc, or none")]
GridOpt = Annotated[Optional[str], typer.Option("--grid", help="Candidates of --select, e.g. 'lambda_uda=0,0.1,0.5,1;epochs=30,100'")]


def adapt_settings(preset: Optional[Preset], *, device: str = "cpu", **flags):
    """AdaptConfig of ``preset`` (default: the project's default preset) with the given flags on top."""
    from ..adapt.config import DEFAULT_PRESET, AdaptConfig

    values = {k: (v.value if isinstance(v, Enum) else v) for k, v in flags.items()}
    return AdaptConfig.from_preset(preset.value if preset else DEFAULT_PRESET, device=device, **values)


def resolve_select(select: Optional[str]) -> Optional[str]:
    """``auto`` -> the default validator; ``none`` -> no selection; None -> the project default."""
    from ..adapt.config import DEFAULT_SELECT
    from ..adapt.select import DEFAULT_VALIDATOR, VALIDATORS
    from ..config import ConfigError

    if select is None:
        select = DEFAULT_SELECT
    if select in (None, "none"):
        return None
    if select == "auto":
        return DEFAULT_VALIDATOR
    if select not in VALIDATORS:
        raise ConfigError(f"unknown --select {select!r}; choose auto, none or one of {', '.join(VALIDATORS)}")
    return select
