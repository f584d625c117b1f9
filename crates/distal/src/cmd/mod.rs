//! One module per subcommand.

pub mod auroc;
pub mod bench;
pub mod dataset;
pub mod experiment;
pub mod knn;
pub mod sim;
