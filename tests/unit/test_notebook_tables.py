"""The notebooks' HTML tables show rounded values (per-column display formats), the frame keeps them."""

import pandas as pd

from curation.viz.charts import display_formats
from curation.viz.notebook import table_html


def test_table_html_rounds_per_column_and_keeps_the_data():
    df = pd.DataFrame({"clip_id": ["a", "b"], "avg_speed": [1.9432450000000003, 10.0], "DE": [0.123456, float("nan")],
                       "similarity": [0.98765, 0.5], "rank": [1, 2]})
    out = table_html(df, "t", key="clip_id", formats=display_formats(df.columns))
    for cell in ('data-col="avg_speed">1.94<', 'data-col="avg_speed">10.00<', 'data-col="DE">0.123<',
                 'data-col="DE">—<', 'data-col="similarity">0.988<', 'data-col="rank">2<', 'data-key="b"'):
        assert cell in out, cell
    assert "1.9432" not in out and df.at[0, "avg_speed"] == 1.9432450000000003
    assert 'data-col="avg_speed">1.943<' in table_html(df, "t")  # without formats: 3 decimals
