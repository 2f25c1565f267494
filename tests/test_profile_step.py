"""Tests of benchmarks/profile_step.py: op names map to module scopes; a tiny run profiles."""

from benchmarks import profile_step


def test_scope_of_op_names():
  fwd = "jit(train_step)/jvp(TSNet.__call__)/SetAbstractionMSG.__call__/vmap()/while"
  bwd = "jit(train_step)/transpose(jvp(SpherePose.__call__))/EncoderLayer.__call__/dot_general"
  assert profile_step.scope_of(fwd) == "TSNet.__call__ > SetAbstractionMSG.__call__ fwd"
  assert profile_step.scope_of(bwd) == "SpherePose.__call__ > EncoderLayer.__call__ bwd"
  assert profile_step.scope_of("jit(train_step)/add") == "(outside the scoped modules) fwd"


def test_op_table_reads_names_shapes_and_op_names():
  text = (
    '  %ynn_fusion.3 = f32[64,256]{1,0} fusion(%a), kind=kCustom, metadata={op_name="jit(f)/x"}\n'
    "  ROOT %tuple = (f32[]) tuple(%b)\n"
  )
  assert profile_step.op_table(text) == {"ynn_fusion.3": ("jit(f)/x", "f32[64,256]{1,0}")}


def test_tiny_step_program_carries_the_module_scopes_and_the_profile_runs(capsys):
  """What the profile can attribute is asserted from the compiled program's op metadata, which
  is deterministic; what a trace of a 2-sample step catches on a loaded machine is not (a run
  under the suite's load once caught 1 ms of ops and no SetAbstractionMSG bwd scope)."""
  from sphere_jax.config import load_config_file

  config = load_config_file("configs/synthetic.py:size=tiny")
  compiled, state, data = profile_step.scoped_step(config, 2)
  scopes = profile_step.program_scopes(compiled)
  for scope in ("TSNet.__call__ > SetAbstractionMSG.__call__ fwd",
                "TSNet.__call__ > SetAbstractionMSG.__call__ bwd",
                "SpherePose.__call__ > EncoderLayer.__call__ fwd",
                "SpherePose.__call__ > EncoderLayer.__call__ bwd"):  # fmt: skip
    assert scope in scopes, sorted(scopes)
  # The wrappers are gone after the compile.
  from sphere_jax.models import tsnet

  assert tsnet.TSNet.__call__.__name__ == "__call__"
  assert not hasattr(tsnet.TSNet.__call__, "__wrapped__")
  # The profiled run itself: it runs and prints its table (its figures are not asserted).
  assert profile_step.report(compiled, state, data, steps=1, top=50, label="tiny")
  out = capsys.readouterr().out
  assert "tiny: " in out and "ms per step (profiled)" in out and "| ms / step |" in out
