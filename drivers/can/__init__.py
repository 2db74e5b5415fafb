"""CAN transport of the Kuavo arm and head motors: the Motorevo frame codec and the joint bus."""
