

def test_a_contract_with_a_stacked_history_is_refused_not_half_filled():
    import dataclasses

    import pytest

    from policy.contract import DEFAULT_CONTRACT

    with pytest.raises(ValueError, match="history"):
        dataclasses.replace(DEFAULT_CONTRACT, history=3)
