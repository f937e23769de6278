//! Layer 3: the model graph. Host tensors ([`tensor`]), weights and configuration ([`config`],
//! [`weights`]), the PEFT merge ([`lora`]) and loading from transformers/PEFT parts ([`load`]),
//! the site adapter ([`site`]) and the GPU student ([`student`]), written as the paper's equations;
//! the teacher readout through a prototype bank ([`teacher`]).

pub mod adapt;
pub mod bank;
pub mod bounds;
pub mod config;
pub mod input_size;
pub mod load;
pub mod lora;
pub mod readout;
pub mod site;
pub mod sizes;
pub mod student;
pub mod synthetic;
pub mod teacher;
pub mod tensor;
pub mod weights;

pub use crate::ops::linear::Tile;
pub use crate::ops::linear::{Precision, PrecisionChoice};
pub use config::{BackboneConfig, HeadsConfig, ModelConfig};
pub use input_size::InputSize;
pub use site::Site;
pub use student::{GemmPath, Maps, Student, StudentOptions};
pub use teacher::{Bank, Teacher};
pub use weights::StudentWeights;
