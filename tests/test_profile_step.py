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


def test_tiny_step_profile_names_the_modules(capsys):
  argv = ["--config=configs/synthetic.py:size=tiny", "--batch=2", "--steps=1", "--top=50"]
  assert profile_step.main(argv) == 0
  out = capsys.readouterr().out
  assert "ms per step (profiled)" in out
  for scope in ("TSNet.__call__ > SetAbstractionMSG.__call__ fwd",
                "TSNet.__call__ > SetAbstractionMSG.__call__ bwd",
                "SpherePose.__call__ > EncoderLayer.__call__ bwd"):  # fmt: skip
    assert scope in out, out
  # The wrappers are gone after the run.
  from sphere_jax.models import tsnet

  assert tsnet.TSNet.__call__.__name__ == "__call__"
  assert not hasattr(tsnet.TSNet.__call__, "__wrapped__")
