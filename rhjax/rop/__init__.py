"""The molecular model: auxin (Eq 1) and ROP (Eqs 2–3) on a compartment mesh.

Layers, each importing only the ones above it: `transport` (the finite-volume Laplacian), `rk4` (the
classical RK4 pieces), `etdrk4` (the diagonalised Laplacian and the exponential ETDRK4 diffrax solver),
`rosenbrock` (the L-stable Rodas4 diffrax solver), `auxin` (Eq 1), `model` (ROP parameters, vector field, Jacobian), `solve` (`solve_rop` and the Newton polish).
"""

from .auxin import AuxinParams as AuxinParams
from .auxin import auxin_equilibrium as auxin_equilibrium
from .auxin import auxin_operator as auxin_operator
from .auxin import auxin_time_stepped as auxin_time_stepped
from .auxin import is_constant as is_constant
from .etdrk4 import ETDRK4 as ETDRK4
from .etdrk4 import SpectralDiffusion as SpectralDiffusion
from .etdrk4 import phi_functions as phi_functions
from .etdrk4 import spectral_diffusion as spectral_diffusion
from .model import RopJacobian as RopJacobian
from .model import RopJacobianValues as RopJacobianValues
from .model import RopParams as RopParams
from .model import RopSystem as RopSystem
from .model import initial_state as initial_state
from .model import max_growth as max_growth
from .model import reaction_jacobian_blocks as reaction_jacobian_blocks
from .model import rop_jacobian as rop_jacobian
from .model import rop_jacobian_pattern as rop_jacobian_pattern
from .model import rop_lambda_max as rop_lambda_max
from .model import rop_reaction as rop_reaction
from .model import rop_system as rop_system
from .model import rop_vector_field as rop_vector_field
from .model import uniform_fixed_point as uniform_fixed_point
from .rk4 import RK4 as RK4
from .rk4 import RK4_STABILITY as RK4_STABILITY
from .rk4 import check_rk4_step as check_rk4_step
from .rk4 import relative_residual as relative_residual
from .rk4 import rk4_step as rk4_step
from .rk4 import rk4_until_steady as rk4_until_steady
from .rosenbrock import BandedLU as BandedLU
from .rosenbrock import DenseLU as DenseLU
from .rosenbrock import HostBandLU as HostBandLU
from .rosenbrock import Rodas4 as Rodas4
from .rosenbrock import SparseLU as SparseLU
from .solve import BAND_FLOPS_MAX as BAND_FLOPS_MAX
from .solve import RODAS4_FIRST_STEP as RODAS4_FIRST_STEP
from .solve import RODAS4_I_GAIN as RODAS4_I_GAIN
from .solve import POLISH_TOL as POLISH_TOL
from .solve import RODAS4_RTOL as RODAS4_RTOL
from .solve import RODAS4_RTOL_UNPOLISHED as RODAS4_RTOL_UNPOLISHED
from .solve import SOLVERS as SOLVERS
from .solve import RopBatch as RopBatch
from .solve import RopSolution as RopSolution
from .solve import SteadyState as SteadyState
from .solve import band_flops as band_flops
from .solve import newton_polish as newton_polish
from .solve import reaction_time_step as reaction_time_step
from .solve import rodas4_controller as rodas4_controller
from .solve import rop_linear_solver as rop_linear_solver
from .solve import rop_steady_state_newton as rop_steady_state_newton
from .solve import solve_rop as solve_rop
from .solve import solve_rop_batch as solve_rop_batch
from .transport import Laplacian as Laplacian
from .transport import laplacian as laplacian
