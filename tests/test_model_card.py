"""The estimator's model card: the template's placeholders are the generator's fields, and a report fills them."""

import string

from tio_gym.model_card import FIELDS, TEMPLATE, write_model_card


def test_the_template_names_exactly_the_fields_the_generator_fills():
    names = {f for _, f, _, _ in string.Formatter().parse(TEMPLATE.read_text()) if f is not None}
    assert names == set(FIELDS)


def test_a_report_fills_the_card_with_its_tables_and_the_realism_it_was_measured_on(tmp_path):
    row = {"method": "TIO-Former", "ate_p": 0.0931, "ate_p_aligned": 0.0504, "rpe_p": 0.003, "rpe_r_deg": 0.029, "edr_pct": 2.34,
           "failure_rate_pct": 0.0, "num_sequences": 185}
    report = {"data": "data/paper", "test_flights": 55, "realism": "datasheet", "rows": [row],
              "ate_by_scene": {"tio_former": {"office": 0.085, "corridor": 0.1}},
              "ate_by_trajectory": {"tio_former": {"circle": 0.102}}, "input_ablation": None,
              "envelope": {f"{n}_{p}": 1.0 for n in ("speed_mps", "acc_xy_mps2", "tilt_deg") for p in ("p50", "p99", "max")}}
    card = write_model_card(report, checkpoint_dir=tmp_path).read_text()  # no checkpoint in tmp_path: no files rows
    assert "| TIO-Former | 0.093 | 0.050 | 0.0030 | 0.029 | 2.34 | 0.0 | 185 |" in card
    assert "| method | corridor | office |" in card and "| tio_former | 0.100 | 0.085 |" in card
    assert "recorded with\nthe `datasheet` sensing realism preset" in card and "Simulation only, on the `datasheet`" in card
    assert "tio-gym eval-estimator --data data/paper --model-card" in card
    assert "{" not in card  # every placeholder filled
