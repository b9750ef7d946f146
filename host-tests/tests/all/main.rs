//! All host tests in one binary (one link of the workspace instead of one per file).

mod backbone_golden;
mod backbone_props;
mod blob_format;
mod c_abi;
mod default_model;
mod heading_search;
mod hostile_clouds;
mod matching_golden;
mod matching_props;
mod pyramid_golden;
mod pyramid_props;
mod reference_golden;
mod reference_stages_golden;
mod reference_transformer;
mod register_e2e;
mod register_props;
mod registration_golden;
mod registration_props;
mod schema_golden;
mod transformer_golden;
mod transformer_props;
mod workspace_pin;
