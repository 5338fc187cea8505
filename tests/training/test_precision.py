"""bf16 autocast is chosen by the hardware: on CUDA and on CPUs with AVX-512 BF16 or AMX, never elsewhere."""

from trainer.training import precision

ZEN3 = "processor : 0\nflags\t\t: fpu sse2 avx avx2 fma vaes vpclmulqdq\n"
SAPPHIRE_RAPIDS = "processor : 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n"


def test_bf16_flags_are_read_from_cpuinfo():
    assert precision.cpu_bf16_flags(ZEN3) == []
    assert precision.cpu_bf16_flags(SAPPHIRE_RAPIDS) == ["avx512_bf16", "amx_bf16"]
    assert precision.cpu_bf16_flags("") == []


def test_autocast_only_where_bf16_is_native(monkeypatch):
    monkeypatch.setattr(precision, "cpu_bf16_flags", lambda: [])
    assert not precision.use_bf16("cpu", True) and precision.use_bf16("cuda", True)
    monkeypatch.setattr(precision, "cpu_bf16_flags", lambda: ["amx_bf16"])
    assert precision.use_bf16("cpu", True) and not precision.use_bf16("cpu", False)
