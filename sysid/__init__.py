"""sysid: differentiable grey-box identification and vibration control of a rotary flexible joint.

Importing the package changes no global JAX setting. Identification needs float64: call
``jax.config.update("jax_enable_x64", True)`` before creating arrays (the ``sysid`` command
does this itself).
"""

from . import analysis as analysis
from . import control as control
from . import data as data
from . import fit_checks as fit_checks
from . import limits as limits
from . import outputs as outputs
from . import plants as plants
from . import shaping as shaping
from . import signals as signals
from .analysis import EmpiricalFrequencyResponse as EmpiricalFrequencyResponse
from .analysis import FrequencyResponse as FrequencyResponse
from .analysis import NonlinearDeparture as NonlinearDeparture
from .analysis import Resonances as Resonances
from .analysis import StepMetrics as StepMetrics
from .analysis import StepResponse as StepResponse
from .analysis import empirical_frequency_response as empirical_frequency_response
from .analysis import frequency_response as frequency_response
from .analysis import nonlinear_departure as nonlinear_departure
from .analysis import resonances as resonances
from .analysis import step_metrics as step_metrics
from .analysis import step_response as step_response
from .analysis import to_control as to_control
from .analysis import zeros as zeros
from .control import ClosedLoop as ClosedLoop
from .control import LoopMetrics as LoopMetrics
from .control import TuneResult as TuneResult
from .control import closed_loop as closed_loop
from .control import tune as tune
from .data import Experiment as Experiment
from .data import load_experiment as load_experiment
from .data import load_quanser_flexlink as load_quanser_flexlink
from .data import parse_columns as parse_columns
from .data import save_experiment as save_experiment
from .data import synthesize as synthesize
from .errors import ArgumentError as ArgumentError
from .errors import DataError as DataError
from .errors import FitError as FitError
from .errors import OutputError as OutputError
from .errors import ParamsError as ParamsError
from .errors import ShapingError as ShapingError
from .errors import SignalError as SignalError
from .errors import SimulationError as SimulationError
from .errors import SysidError as SysidError
from .errors import WorkLimitError as WorkLimitError
from .identify import DEFAULT_FREE as DEFAULT_FREE
from .identify import Comparison as Comparison
from .identify import FitResult as FitResult
from .identify import Identifiability as Identifiability
from .identify import compare as compare
from .identify import fit as fit
from .metrics import WhitenessTest as WhitenessTest
from .metrics import fit_percent as fit_percent
from .metrics import rmse as rmse
from .metrics import whiteness as whiteness
from .model import COULOMB_SMOOTHING as COULOMB_SMOOTHING
from .model import OUTPUT_NAMES as OUTPUT_NAMES
from .model import STATE_NAMES as STATE_NAMES
from .model import LinearModel as LinearModel
from .model import Modes as Modes
from .model import critical_voltage as critical_voltage
from .model import energy as energy
from .model import linear_model as linear_model
from .model import linearize as linearize
from .model import modes as modes
from .model import motor_gains as motor_gains
from .model import static_equilibrium as static_equilibrium
from .model import vector_field as vector_field
from .params import NAMED_SETS as NAMED_SETS
from .params import PARAM_NAMES as PARAM_NAMES
from .params import PARAM_RANGES as PARAM_RANGES
from .params import PARAM_UNITS as PARAM_UNITS
from .params import Params as Params
from .params import check_laws as check_laws
from .params import load_params as load_params
from .params import out_of_range as out_of_range
from .params import read_params as read_params
from .params import save_params as save_params
from .params import spring_stiffness as spring_stiffness
from .plants import FLEXJOINT as FLEXJOINT
from .plants import FlexLink as FlexLink
from .plants import Plant as Plant
from .plants import get_plant as get_plant
from .progress import Progress as Progress
from .shaping import Shaper as Shaper
from .shaping import ShaperDesign as ShaperDesign
from .simulate import Trajectory as Trajectory
from .simulate import discretize as discretize
from .simulate import shard_batch as shard_batch
from .simulate import simulate as simulate

__version__ = "0.1.0"
