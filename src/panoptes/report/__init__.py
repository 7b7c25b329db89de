"""Reports: evaluation results from MLflow as Markdown tables and bar charts."""
