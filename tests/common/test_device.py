"""The CPU's name in timings: the model name alone does not tell one generation from another."""

from ace0_core.common.device import cpu_name

ZEN3 = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC\nflags\t\t: avx2\n"
ZEN5 = ZEN3.replace("cpu family\t: 25", "cpu family\t: 26").replace("model\t\t: 1", "model\t\t: 2")


def test_the_cpu_name_carries_family_and_model_so_two_generations_of_one_model_name_differ():
    assert cpu_name(ZEN3) == "AMD EPYC (family 25, model 1)"
    assert cpu_name(ZEN5) == "AMD EPYC (family 26, model 2)"


def test_without_family_and_model_lines_the_model_name_stands_alone():
    assert cpu_name("model name\t: Some CPU\n") == "Some CPU"
