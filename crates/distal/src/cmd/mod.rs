//! One module per subcommand.

pub mod auroc;
pub mod bench;
pub mod dataset;
pub mod experiment;
pub mod knn;
pub mod serve;
pub mod sim;
pub mod sim_eval;
pub mod value;
