"""The real SRV02 flexible-link log (read from ../shared, skipped when it is not there):
fit on the first half, open-loop validation on the second."""

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[1] / "experiments" / "real_flexlink.py"
spec = importlib.util.spec_from_file_location("real_flexlink", SCRIPT)
real_flexlink = importlib.util.module_from_spec(spec)
spec.loader.exec_module(real_flexlink)


@pytest.mark.skipif(not real_flexlink.DEFAULT_DATA.is_dir(), reason="no ../shared/data/real")
def test_real_log_fit_validates_open_loop(tmp_path):
    numbers = tmp_path / "real.json"
    assert real_flexlink.main(["--out", str(tmp_path / "real.png"), "--json", str(numbers)]) == 0
    result = json.loads(numbers.read_text())
    # Measured 89.9 / 84.2 % on the fitted half and 91.9 / 84.9 % on the validation half.
    assert result["fit_percent"]["theta"] > 88 and result["fit_percent"]["alpha"] > 82
    assert result["validation_fit_percent"]["theta"] > 90
    assert result["validation_fit_percent"]["alpha"] > 83
    assert 1.0 < result["params"]["Ks"] < 1.6 and result["params"]["Tc"] > 0.01
    assert (tmp_path / "real.png").read_bytes()[:4] == b"\x89PNG"


def test_missing_folder_is_skipped_cleanly(tmp_path, capsys):
    assert real_flexlink.main(["--data", str(tmp_path / "absent")]) == 0
    assert "skipped" in capsys.readouterr().out
